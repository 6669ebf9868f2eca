"""Notebook 12's parts: rendered sim frames (rugbot.sim.video) and the equal-data curves (rugbot.data_volume)."""
import numpy as np
import pandas as pd
import pytest

from rugbot import params, toy
from rugbot.features import FrameTableError


def small(**extra):
    """The quick profile cut to two sim episodes, one of them rendered at every 80th frame."""
    return params.load("quick", overrides={"sim.episodes": 2, "data_volume.render_episodes": 1,
                                           "data_volume.render_every": 80, **extra})


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_rendered_frame_shows_the_hook_where_the_feature_row_puts_it(cache):
    """Decoded from the cached video: the hook's pixels (the frame against one rendered with the hook
    hidden) hold the tip projected through the one camera, and lie within a few pixels of where the
    frame's feature row puts the hook (x, y back through the warp-frame box)."""
    from rugbot.sim import table as T, video as V
    from rugbot.vision.frames import read_video_frames

    p = small()
    vids = V.videos(p, progress=False)
    assert list(vids["episode"]) == ["sim_0000"]
    rows = V.frame_rows(T.dataset(p, progress=False), vids)
    assert (rows["frame"] % 80 == 0).all() and (rows["video_frame"] == rows["frame"] // 80).all()
    got, failed = read_video_frames(vids["video"].iloc[0], rows["video_frame"])
    assert not failed and len(got) == len(rows)

    cam = V.OverheadCamera(p)
    try:
        ep = T.replay(p, 0, cam.ctx)
        m = cam.ctx.scene.model
        hook = [m.geom(n).id for n in ("hook_shaft", "hook_barb", "hook_clamp")]
        u0, v0, u1, v1 = cam.box_px()
        checked = 0
        for _, r in rows.iterrows():
            f = int(r["frame"])
            shown = cam.frame(ep, f).astype(int)
            # the video holds this frame (mp4 is lossy: close, not equal)
            assert np.abs(got[int(r["video_frame"])].astype(int) - shown).mean() < 4.0, f
            m.geom_rgba[hook, 3] = 0.0
            hidden = cam.frame(ep, f).astype(int)
            m.geom_rgba[hook, 3] = 1.0
            mask = np.abs(shown - hidden).sum(-1) > 30
            if mask.sum() < 30:          # the hook under the arm from above: nothing to compare
                continue
            vv, uu = np.nonzero(mask)
            tip = cam.camera.project(ep.tip[f])
            feat = (u0 + r["hook_x"] * (u1 - u0), v0 + r["hook_y"] * (v1 - v0))
            assert np.hypot(uu - tip[0], vv - tip[1]).min() <= 3.0, f
            assert np.hypot(uu - feat[0], vv - feat[1]).min() <= 6.0, f
            checked += 1
        assert checked >= len(rows) // 2
    finally:
        cam.close()


def test_a_cut_short_render_is_quarantined_and_rendered_again(cache):
    from rugbot.cache import check_sealed
    from rugbot.sim import video as V

    p = small()
    path = V.video_path(p, 0)
    V.videos(p, progress=False)
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[: size // 2])
    V.videos(p, progress=False)
    assert path.stat().st_size == size and check_sealed(path, "test")
    assert len(list(path.parent.glob("*.bad-*"))) >= 1          # the cut-short entry was kept aside, not used


@pytest.mark.parametrize("override, match", [({"data_volume.render_episodes": 0}, "greater than or equal to 1"),
                                             ({"data_volume.render_episodes": 7}, "exceeds sim.episodes"),
                                             ({"data_volume.sizes": [100, 50]}, "increasing"),
                                             ({"data_volume.sim_share": 1.0}, "less than 1")])
def test_a_frame_budget_outside_the_dataset_is_refused_at_params_load(override, match):
    with pytest.raises(params.ParamsError, match=match):
        params.load("quick", overrides=override)


def test_more_data_never_hurts_a_deterministic_toy_model_with_a_known_optimum():
    """The plumbing of the curves: each size's frames hold the smaller sizes' frames, mixed(n)'s real
    frames are real_only's at n(1 - share), and every class is there. A lookup model (a frame's key ->
    its label; an unseen key -> class 0) reaches its optimum when it has seen every key, so its
    macro-F1 on fixed test frames can only rise with nested training sets."""
    from rugbot import data_volume as DV
    from rugbot.metrics import macro_f1
    from rugbot.runs import regime_rows

    ft = toy.frame_table(n_sim=4, n_real=(4, 1, 2), frames=150)
    rng = np.random.default_rng(0)
    key = rng.integers(0, 400, len(ft))               # a frame's key, and the label it determines
    lut = rng.integers(0, 7, 400)
    ft["label"] = lut[key]
    train = regime_rows(ft, "mixed")["train"]
    test = np.flatnonzero(regime_rows(ft, "mixed")["test"])
    sub = {"sim_episodes": sorted(ft.loc[ft["domain"] == "sim", "episode"].unique()), "every": 1, "seed": 3}
    scores, previous = {}, {}
    for regime in DV.REGIMES:
        for size in (20, 40, 80, 160, 320):
            n_real, n_sim = DV.composition(size, regime, 0.5)
            rows = DV.training_rows(ft, train, {**sub, "real": n_real, "sim": n_sim})
            assert len(rows) == size and len(np.unique(ft["label"].to_numpy()[rows])) == 7
            assert set(previous.get(regime, [])) <= set(rows)
            previous[regime] = rows
            seen = dict(zip(key[rows], ft["label"].to_numpy()[rows]))
            pred = np.array([seen.get(k, 0) for k in key[test]])
            scores[(regime, size)] = macro_f1(ft["label"].to_numpy()[test], pred)
        curve = [scores[(regime, s)] for s in (20, 40, 80, 160, 320)]
        assert all(b >= a for a, b in zip(curve, curve[1:])) and curve[-1] > curve[0], (regime, curve)
    for size in (40, 80, 160, 320):                   # mixed(n)'s real part is real_only(n / 2)'s frames
        mixed = DV.training_rows(ft, train, {**sub, "real": size // 2, "sim": size // 2})
        real = DV.training_rows(ft, train, {**sub, "real": size // 2, "sim": 0})
        assert set(real) <= set(mixed) and (ft["domain"].to_numpy()[np.setdiff1d(mixed, real)] == "sim").all()
    with pytest.raises(FrameTableError, match="asks for 9999 real training frames"):
        DV.training_rows(ft, train, {**sub, "real": 9999, "sim": 0})


def test_a_run_with_no_train_subset_keeps_its_key():
    """notebook 12's field is left out of a spec's dict unless set, so every stored run keeps its key."""
    from dataclasses import replace

    from rugbot import runs

    ft = toy.frame_table()
    spec = runs.make_spec(params.load("quick"), ft, "logreg_window")
    assert "train_subset" not in spec.as_dict()
    other = replace(spec, train_subset={"real": 10, "sim": 0, "sim_episodes": [], "every": 1, "seed": 0})
    assert other.key != spec.key and other.as_dict()["train_subset"]["real"] == 10


def test_the_plan_says_which_sizes_cannot_run():
    from rugbot import data_volume as DV

    p = params.load("quick", overrides={"data_volume.sizes": [40, 100000]})
    plan = DV.plan(p, toy.frame_table()).set_index(["Regime", "Size"])["Status"]   # the toy's sim episodes are not sim_XXXX:
    assert plan[("real_only", 40)] == ""                                            # nothing of them is rendered
    assert plan[("mixed", 40)] == "not run (only 0 rendered sim frames: data_volume.render_episodes, render_every)"
    assert plan[("real_only", 100000)] == "not run (only 600 real training frames)"
    assert set(DV.specs(p, toy.frame_table())) == {(m, "real_only", 40) for m in p.data_volume.models}


def test_appearance_heads_fitted_in_two_processes_are_those_fitted_in_one():
    from rugbot import data_volume as DV

    p = params.load("quick", overrides={"data_volume.sizes": [30, 60], "data_volume.bootstrap": 20})
    rng = np.random.default_rng(1)
    n_tr, n_te = 90, 40
    label = rng.integers(0, 7, n_tr + n_te)
    label[:7] = label[n_tr:n_tr + 7] = np.arange(7)
    fr = pd.DataFrame({"label": label, "domain": ["real"] * 60 + ["sim"] * 30 + ["real"] * n_te,
                       "order": np.r_[np.arange(60), np.arange(30), -np.ones(n_te, int)],
                       "use": ["train"] * n_tr + ["test"] * n_te,
                       "episode": [f"c{i % 4}" for i in range(n_tr + n_te)]})
    X = (rng.normal(size=(n_tr + n_te, 24)) + 2 * np.eye(7, 24)[label]).astype(np.float32)
    ok = np.ones(len(fr), bool)
    one = DV.appearance_rows(p.model_copy(update={"experiments": p.experiments.model_copy(update={"workers": 1})}), fr, X, ok, "hog")
    two = DV.appearance_rows(p.model_copy(update={"experiments": p.experiments.model_copy(update={"workers": 2})}), fr, X, ok, "hog")
    assert pd.DataFrame(one).equals(pd.DataFrame(two))
    assert [r["Status"] for r in one] == ["run"] * 4
