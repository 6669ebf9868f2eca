"""The diagnostics of why ours differs (issue 29): each recovers a known answer on toy data."""
import numpy as np
import pytest
import torch

from rugbot import diagnostics as D, toy
from rugbot.models.lstm import LSTMNet
from rugbot.sequences import runs_of
from rugbot.taxonomy import SubAction


def _real_table(seed=0):
    """A toy table whose real clips' hook features are noise, the same distribution for every class."""
    ft = toy.frame_table(n_sim=2, n_real=(6, 2, 4), frames=200, seed=seed)
    rng = np.random.default_rng(seed)
    for c in ("hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged"):
        ft[c] = rng.normal(size=len(ft)).astype(np.float32)
    return ft


def test_separable_classes_score_near_one_and_one_distribution_near_chance():
    ft = _real_table()
    loops = ft["label"].isin([SubAction.LOOP_R, SubAction.LOOP_L]).to_numpy()
    x = ft["hook_x"].to_numpy()
    ft["hook_x"] = np.where(loops, np.where(ft["label"] == SubAction.LOOP_R, 2.0, -2.0) + 0.1 * x, x).astype(np.float32)
    t = D.pair_separability(ft, width=1, pairs=[("LOOP_R", "LOOP_L"), ("GRASP", "RESET")], folds=3, n_boot=20,
                            max_iter=50).set_index(["pair", "features"])
    assert t.loc[("LOOP_R / LOOP_L", "single frames"), "balanced accuracy"] > 0.97
    assert abs(t.loc[("GRASP / RESET", "single frames"), "balanced accuracy"] - 0.5) < 0.08
    assert abs(t.loc[("GRASP / RESET", "single frames"), "auc"] - 0.5) < 0.08


def test_mirrored_loops_cannot_be_told_apart_by_position_alone_but_by_their_motion():
    """LOOP_R goes round the pair one way, LOOP_L the mirror way: the same positions, visited in
    the opposite order."""
    ft = _real_table(1)
    lab, keys = ft["label"].to_numpy(), (ft["domain"] + ft["episode"]).to_numpy()
    starts, ends, vals = runs_of(lab, keys)
    x, y = ft["hook_x"].to_numpy().copy(), ft["hook_y"].to_numpy().copy()
    for a, b, v in zip(starts, ends, vals):
        if v in (SubAction.LOOP_R, SubAction.LOOP_L):
            phi = np.linspace(0, 2 * np.pi, b - a, endpoint=False)
            x[a:b] = np.sin(phi) if v == SubAction.LOOP_R else -np.sin(phi)
            y[a:b] = np.cos(phi)
    ft["hook_x"], ft["hook_y"] = x, y
    t = D.pair_separability(ft, width=5, pairs=[("LOOP_R", "LOOP_L")], folds=3, n_boot=0, max_iter=100,
                            columns=("hook_x", "hook_y")).set_index("features")
    assert abs(t.loc["single frames", "balanced accuracy"] - 0.5) < 0.1      # position alone: the same cloud
    assert t.loc["5-frame windows", "balanced accuracy"] > 0.85                # the order of the positions differs


def test_relative_position_recovers_what_the_pair_moves():
    """Each knot cycle is tied at another pair (anywhere along the warp): the loops circle the pair,
    the other sub-actions stay 2 away from it. Absolute x says little; x relative to the pair
    (estimated from the loop frames) tells a loop from the rest."""
    ft = _real_table(2)
    rng = np.random.default_rng(2)
    lab = ft["label"].to_numpy()
    cycle = np.cumsum((lab == SubAction.GRASP) & (np.r_[-1, lab[:-1]] != SubAction.GRASP))
    pair = rng.uniform(0, 10, cycle.max() + 1)[cycle]
    loops = np.isin(lab, [SubAction.LOOP_R, SubAction.LOOP_L])
    phase = np.zeros(len(ft))
    for a, b, v in zip(*runs_of(lab, (ft["domain"] + ft["episode"]).to_numpy())):
        phase[a:b] = np.linspace(0, 2 * np.pi, b - a, endpoint=False)       # once round the pair a loop
    ft["hook_x"] = (pair + np.where(loops, 0.5 * np.sin(phase), 2.0 + 0.1 * rng.normal(size=len(ft)))).astype(np.float32)
    assert np.allclose(D.active_pair_x(ft)[loops], pair[loops], atol=0.15)
    t = D.position_information(ft, folds=3, n_boot=0, max_iter=60).set_index(["class", "features"])["auc"]
    rel, ab = "relative to the active pair (x - pair x, y)", "absolute (x, y)"
    assert t[("LOOP_R", rel)] > 0.85 and t[("LOOP_R", rel)] > t[("LOOP_R", ab)] + 0.2


def test_an_ablation_that_leaves_only_zeros_is_measured_as_such():
    ft = toy.frame_table(n_sim=2, n_real=(2, 1, 2), frames=100)
    t = D.zero_columns(ft).set_index("ablation")["real test rows all zero"]
    assert t["no_hook_kin"] == 1.0 and t["full"] == 0.0


def test_the_lstm_candidates_change_only_what_they_name():
    torch.manual_seed(0)
    stated = LSTMNet(13)
    torch.manual_seed(0)
    last, bare = LSTMNet(13, pool="last"), LSTMNet(13, input_norm=False)
    last.load_state_dict(stated.state_dict())
    x = torch.randn(4, 11, 13)
    h, _ = stated.lstm(stated.norm(x))
    assert torch.allclose(last(x), stated.head(h[:, -1]), atol=1e-6)          # the last frame's state, not the mean
    assert not hasattr(bare.norm, "weight") and bare(x).shape == (4, 7)
    with pytest.raises(ValueError, match="lstm pool: 'max'"):
        LSTMNet(13, pool="max")


def test_folds_beyond_the_recordings_are_refused_in_one_line():
    """How many recordings there are is the data's (a user's clips folder), so the diagnostics refuse,
    naming both numbers and the key, when they run -- not a params file that other sections can use."""
    from rugbot.errors import RugbotError
    from rugbot.grouped_cv import TooFewRecordings
    ft = toy.frame_table(n_sim=2, n_real=(2, 1, 1), frames=100)        # 4 clips: 5 folds cannot be grouped by clip
    with pytest.raises(TooFewRecordings, match=r"4 recordings, fewer than 5 folds \(sensitivity.folds\)") as e:
        D.pair_separability(ft, width=1, pairs=[("GRASP", "RESET")], folds=5, n_boot=0, max_iter=10)
    assert isinstance(e.value, RugbotError)


def test_a_class_the_real_clips_lack_is_reported_not_fitted():
    """Recorded clips without one sub-action (say, no ADVANCE): its pairs say so, the rest are measured."""
    ft = _real_table(3)
    ft = ft[~((ft["domain"] == "real") & (ft["label"] == SubAction.ADVANCE))].reset_index(drop=True)
    ft["frame"] = ft.groupby(["domain", "episode"]).cumcount()
    t = D.pair_separability(ft, width=1, pairs=[("GRASP", "RESET"), ("PULL", "ADVANCE")], folds=3, n_boot=0, max_iter=10)
    assert t.set_index("pair").loc["PULL / ADVANCE", "features"].startswith("not measured")
    assert (t.loc[t["pair"] == "GRASP / RESET", "windows"] > 0).all()
    assert "ADVANCE" not in set(D.position_information(ft, folds=3, n_boot=0, max_iter=10)["class"])
