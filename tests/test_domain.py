"""The domain-gap measurements of notebook 06 on toy domains whose answers are known."""
import numpy as np
import pandas as pd
import pytest

from rugbot import domain
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS
from rugbot.taxonomy import NAMES


def toy_table(shift: float, seed: int = 0, recordings: int = 12, frames: int = 120) -> pd.DataFrame:
    """Two domains of smooth noise around the frame centre; the real one's hook_x is moved by ``shift``."""
    rng = np.random.default_rng(seed)
    parts = []
    for dom in ("sim", "real"):
        for e in range(recordings):
            smooth = lambda: np.convolve(rng.normal(0, 0.05, frames + 9), np.ones(10) / 10, mode="valid")  # noqa: E731
            x = 0.5 + smooth() + (shift if dom == "real" else 0.0)
            y = 0.5 + smooth()
            f = np.zeros((frames, len(FEATURE_NAMES)), np.float32)
            f[:, 0], f[:, 1] = x, y
            f[1:, 2], f[1:, 3] = np.diff(x), np.diff(y)
            f[:, 6] = (np.abs(x - 0.5) < 0.02).astype(np.float32)
            d = pd.DataFrame(f, columns=list(FEATURE_NAMES))
            d.insert(0, "label", np.repeat(np.arange(len(NAMES)), -(-frames // len(NAMES)))[:frames])
            d.insert(0, "split", "train")
            d.insert(0, "frame", np.arange(frames))
            d.insert(0, "episode", f"{dom}_{e:02d}")
            d.insert(0, "source", dom)
            d.insert(0, "domain", dom)
            parts.append(d)
    return pd.concat(parts, ignore_index=True)[list(FRAME_COLUMNS)]


def test_classifier_separates_different_domains_and_not_one_domain():
    feats = {"position": ("hook_x", "hook_y")}
    apart = domain.domain_classifier(toy_table(0.15), width=5, feature_sets=feats, n_boot=50, max_iter=50, single_frames=False)
    same = domain.domain_classifier(toy_table(0.0), width=5, feature_sets=feats, n_boot=50, max_iter=50, single_frames=False)
    assert apart["auc"].iloc[0] > 0.9 and apart["auc_ci_low"].iloc[0] > 0.75
    assert abs(same["auc"].iloc[0] - 0.5) < 0.15
    assert same["auc_ci_low"].iloc[0] <= same["auc"].iloc[0] <= same["auc_ci_high"].iloc[0]
    # the folds of every set fit in two one-thread processes: the same fits, the same table
    two = domain.domain_classifier(toy_table(0.15), width=5, feature_sets={**feats, "velocity": ("hook_vx", "hook_vy")},
                                   n_boot=50, max_iter=50, single_frames=False, workers=2)
    assert two.iloc[:1].equals(apart)


def test_folds_are_grouped_by_recording():
    # labels that are a property of the recording only: grouped folds cannot learn them from other recordings
    X = np.repeat(np.arange(20.0), 30)[:, None]                 # each recording has its own constant value
    y = np.repeat(np.arange(20) % 2, 30)
    g = np.repeat(np.arange(20), 30)
    auc, *_ = domain.grouped_auc(X, y, g, n_boot=0, max_iter=20)
    assert auc < 0.75                                             # ungrouped folds would score 1.0 here
    with pytest.raises(ValueError, match="fewer than 5 folds"):
        domain.grouped_auc(X[:60], y[:60], g[:60], n_boot=0, max_iter=20)


def test_gap_table_and_durations():
    ft = toy_table(0.1)
    g = domain.gap_table(ft)
    assert list(g.columns[:6]) == ["class", "feature", "sim_mean", "sim_sd", "real_mean", "real_sd"]
    assert len(g) == len(NAMES) * len(domain.SHARED)
    x = g[g["feature"] == "hook_x"]
    assert np.allclose(x["real_mean"] - x["sim_mean"], 0.1, atol=0.03)
    chk = domain.position_check(g)
    assert (chk["within"].str.startswith("no")).all()
    d = domain.duration_table(ft)
    assert np.allclose(d["sim_mean"], d["real_mean"]) and np.allclose(d["sim / real"], 1.0)
    segs = domain.segment_durations(ft)
    assert segs["frames"].sum() == len(ft)
    assert domain.real_label(ft.assign(source="surrogate")) == "real (surrogate)"
    mixed = ft.assign(source=np.where(ft["episode"].str.endswith("0"), "recorded", "surrogate"))
    assert domain.real_label(mixed) == "real"
    assert domain.real_label(ft.assign(source=np.where(ft["domain"] == "real", "recorded", "sim"))) == "real (recorded)"


def test_the_paper_profile_sizes_the_domain_classifier_as_its_committed_outputs_were_made():
    """Notebook 06 passes ``params.domain`` to the classifier; the paper profile's sizes are the ones
    its outputs were made with before they became params (the function's defaults), and the quick
    profile's are smaller."""
    import inspect

    from rugbot import params
    sig = inspect.signature(domain.domain_classifier).parameters
    defaults = {"folds": sig["folds"].default, "max_iter": sig["max_iter"].default,
                "bootstrap": sig["n_boot"].default, "frames_per_domain": sig["per_domain"].default}
    assert params.load("paper").domain.model_dump() == defaults
    quick = params.load("quick").domain
    assert quick.max_iter < defaults["max_iter"] and quick.folds <= defaults["folds"]
