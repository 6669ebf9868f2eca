"""The surrogate's assumptions as parameters (rugbot.params AssumptionParams) and notebook 10's
sensitivity grid (rugbot.sensitivity): each variant changes what it says and nothing else."""
import numpy as np
import pandas as pd
import pytest

from rugbot import knot, params, recordings, sensitivity as S
from rugbot.knot import KNOT
from rugbot.recordings import surrogate
from rugbot.recordings.features import with_tracker_noise
from rugbot.sim import table
from rugbot.sim.episode import Context, plan, rng_for, simulate
from rugbot.taxonomy import SubAction
from rugbot.warp import Warp

P = params.load("quick")
STILL = surrogate.Human(duration_sigma=0.0, via_scatter=0.0, tremor_amp_m=0.0)


def _with(p: params.Params, **assumptions) -> params.Params:
    d = p.model_dump(mode="json")
    d["assumptions"].update(assumptions)
    return params.Params.model_validate(d)


def _quiet(p: params.Params) -> params.Params:
    d = p.model_dump(mode="json")
    d["sim"].update(joint_noise_rad=0.0, feature_noise=0.0, duration_jitter=0.0)
    d["recordings"]["surrogate"].update(tempo_sigma=0.0, hesitation_prob=0.0, redo_loop_prob=0.0)
    return params.Params.model_validate(d)


# --- params: one line naming the key ------------------------------------------------------------
@pytest.mark.parametrize("overrides, msg", [
    ({"sensitivity.variants": {"x": {"start_par": 2, "why": "a reason long enough"}}},
     "sensitivity.variants.x.start_par: unknown key (allowed: start_pair, loops, tracker_noise_mm, why)"),
    ({"sensitivity.variants": {"x": {"start_pair": 7, "why": "a reason long enough"}}},
     "sensitivity.variants.x.start_pair: pair 7 leaves no room for a run of 2 knots on 8 pairs (allowed: cycle or 0..6)"),
    ({"assumptions.start_pair": 9}, "assumptions.start_pair: pair 9 leaves no room"),
    ({"assumptions.start_pair": "middle"}, "assumptions.start_pair: Input should be 'cycle'; or Input should be a valid integer"),
    ({"assumptions.loops": "crossed"}, "assumptions.loops: Input should be 'mirrored' or 'same_turn'"),
    ({"assumptions.tracker_noise_mm": -1.0}, "assumptions.tracker_noise_mm: Input should be greater than or equal to 0"),
    ({"sensitivity.variants": {"baseline": {"loops": "same_turn", "why": "a reason long enough"}}}, "other than 'baseline'"),
    ({"sensitivity.variants": {"x": {"why": "a reason long enough"}}}, "variant 'x' changes no assumption"),
    ({"sensitivity.variants": {"x": {"loops": "same_turn"}}}, "sensitivity.variants.x.why: required key is missing"),
    ({"sensitivity.clips": 7}, "must equal clips (7)"),
])
def test_a_bad_variant_or_assumption_is_refused_at_load_naming_the_key(overrides, msg):
    with pytest.raises(params.ParamsError, match=None) as e:
        params.load("quick", overrides)
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_an_unknown_variant_name_is_refused_naming_the_ones_defined():
    with pytest.raises(params.ParamsError, match="no variant 'fixed' .defined: fixed_start, same_turn, tracker_noise"):
        P.variant_assumptions("fixed")


def test_the_defaults_are_todays_behaviour_and_leave_every_cache_key_alone():
    a = P.assumptions
    assert (a.start_pair, a.loops, a.tracker_noise_mm) == ("cycle", "mirrored", 0.0)
    assert knot.knot_of(P) is KNOT and a.changed("start_pair", "loops", "tracker_noise_mm") == {}
    # the keys the caches had before the assumptions were parameters (sim) or only lost n_clips (surrogate)
    assert KNOT.key(P.warp) == "eb747a1a9b03fbd7"
    assert table.cache_key(params.load("paper")) == "f089c029647eb258"


def test_clip_i_is_the_same_clip_in_a_render_set_of_any_size_and_variants_key_their_own():
    base = surrogate.surrogate_key(P)
    assert surrogate.surrogate_key(S.variant_params(P, "baseline")) == base       # the grid's baseline reuses the clips
    assert surrogate.surrogate_key(_with(P, tracker_noise_mm=2.0)) == base         # noise is added after tracking
    keys = {surrogate.surrogate_key(_with(P, start_pair=2)), surrogate.surrogate_key(_with(P, loops="same_turn")), base}
    assert len(keys) == 3
    assert table.cache_key(_with(P, start_pair=2)) != table.cache_key(P) != table.cache_key(_with(P, loops="same_turn"))
    assert table.cache_key(_with(P, tracker_noise_mm=2.0)) == table.cache_key(P)


# --- start pair ------------------------------------------------------------------------------------
def test_a_fixed_start_pair_puts_every_knot_of_every_recording_at_that_pair_and_changes_nothing_else():
    fixed = _with(P, start_pair=2)
    k = P.sim.knots_per_episode
    for index in range(6):
        # the robot: the same instances (labels, frames, joint noise), every run from pair 2
        s0, cyc = plan(P, rng_for(P.seed, index, 0), index)
        s1, fix = plan(fixed, rng_for(P.seed, index, 0), index)
        assert s0 == knot.start_pair(index, P.warp.n_pairs, k) and s1 == 2
        assert [(g.label, g.frames) for g in cyc] == [(g.label, g.frames) for g in fix]
        assert all(np.array_equal(a.offset, b.offset) for a, b in zip(cyc, fix))
        assert [g.pair - s1 for g in fix] == [g.pair - s0 for g in cyc]
        assert sorted({g.pair for g in fix if g.label == SubAction.PULL}) == list(range(2, 2 + k))
        # the person: the same timeline (labels, times), every knot at pairs 2.., points moved by whole pairs
        demo = lambda start: surrogate.Demonstrator(P.recordings, P.warp, np.random.default_rng(index), STILL,  # noqa: E731
                                                    index=index, start=start)
        (tc, _), (tf, _) = demo("cycle").timeline(), demo(2).timeline()
        assert [(g.label, g.t0, g.t1) for g in tc] == [(g.label, g.t0, g.t1) for g in tf]
        assert sorted({g.pair for g in tf if g.label == SubAction.PULL}) == list(range(2, 2 + k))
        shift = (2 - s0) * P.warp.pair_pitch_m
        for a, b in zip(tc, tf):
            if a.label in (SubAction.LOOP_R, SubAction.LOOP_L, SubAction.PULL, SubAction.BEAT):   # all at the pair
                np.testing.assert_allclose(b.moves[-1].points[1:, 0] - a.moves[-1].points[1:, 0], shift, atol=1e-12)
                np.testing.assert_array_equal(b.moves[-1].points[1:, 1:], a.moves[-1].points[1:, 1:])


# --- loops -----------------------------------------------------------------------------------------
def test_same_turn_moves_only_loop_l_onto_loop_rs_turn():
    st = knot.knot_of(_with(P, loops="same_turn"))
    assert st.loops == "same_turn" and st.key(P.warp) != KNOT.key(P.warp)
    st.check(P.warp)
    for a in SubAction:
        if a != SubAction.LOOP_L:
            assert st.vias(a, P.warp) == KNOT.vias(a, P.warp)
    mir, same, right = (np.array([[v.phase, v.u, v.v, v.w] for v in k.vias(lab, P.warp)])
                        for k, lab in ((KNOT, SubAction.LOOP_L), (st, SubAction.LOOP_L), (KNOT, SubAction.LOOP_R)))
    np.testing.assert_array_equal(same[:, [0, 2, 3]], mir[:, [0, 2, 3]])       # phases, v, w: the same path in depth
    gap = P.warp.thread_gap_m
    # mirrored: LOOP_L's u is -LOOP_R's; same turn: it is LOOP_R's moved one thread gap to the left (between the
    # ends at the pair centre), so it turns the same way round
    np.testing.assert_allclose(mir[:, 1], -right[:, 1], atol=1e-12)
    np.testing.assert_allclose(same[1:-1, 1], right[1:-1, 1] - gap, atol=1e-12)
    with pytest.raises(knot.ChoreographyError, match="loops 'crossed'"):
        knot.Knot(loops="crossed").check(P.warp)


def test_the_robot_and_the_person_tie_same_turn_loops_within_tolerance():
    q = _quiet(_with(P, loops="same_turn"))
    st = knot.knot_of(q)
    ctx = Context(q)
    assert ctx.knot == st
    ep = simulate(ctx, 0, 0)
    seg = ep.segment_of_frame()
    for i, s in enumerate(ep.segments):
        if s.label != SubAction.LOOP_L:
            continue
        path = ep.tip[seg == i] - [0, 0, ctx.scene.warp_z]
        near = []
        for v in st.vias(SubAction.LOOP_L, q.warp)[1:-1]:
            dist = np.linalg.norm(path - st.world(v, q.warp, s.pair, 0.0), axis=1)
            assert dist.min() < v.tol_m + 0.002, v.name
            near.append(int(dist.argmin()))
        assert near == sorted(near)        # in the knot's order: down between the threads first, up outside after
    # the person: the same timeline and points, but LOOP_L's two side points
    demo = lambda k: surrogate.Demonstrator(q.recordings, q.warp, np.random.default_rng(3), STILL, knot=k)  # noqa: E731
    (a, _), (b, _) = demo(KNOT).timeline(), demo(st).timeline()
    assert [(g.label, g.t0, g.t1, g.pair) for g in a] == [(g.label, g.t0, g.t1, g.pair) for g in b]
    for x, y in zip(a, b):
        px, py = x.moves[-1].points, y.moves[-1].points
        differ = sorted(np.flatnonzero(np.abs(px - py).max(1) > 1e-12))
        assert differ == ([3, 5] if x.label == SubAction.LOOP_L else []), x.label


# --- tracker noise ---------------------------------------------------------------------------------
def test_tracker_noise_has_its_sd_in_mm_and_leaves_missed_frames_missed():
    w = Warp(P.warp)
    n = 40_000
    tr = pd.DataFrame({"x": np.full(n, 0.5), "y": np.full(n, 0.4)})
    tr.loc[::10, ["x", "y"]] = np.nan
    out = with_tracker_noise(tr, 2.0, w, np.random.default_rng(0))
    assert out["x"].isna().sum() == tr["x"].isna().sum() and tr["x"].notna().all() == False  # noqa: E712
    dx_mm = (out["x"] - tr["x"]).dropna() * P.warp.frame_width_m * 1000
    dy_mm = (out["y"] - tr["y"]).dropna() * P.warp.frame_height_m * 1000
    assert abs(dx_mm.std() - 2.0) < 0.05 and abs(dy_mm.std() - 2.0) < 0.05 and abs(dx_mm.mean()) < 0.05
    pd.testing.assert_frame_equal(with_tracker_noise(tr, 0.0, w, np.random.default_rng(0)), tr)


def test_tracker_noise_changes_only_the_real_hook_position_and_what_is_computed_from_it(quick_cache, monkeypatch):
    monkeypatch.setenv("RUGBOT_CACHE", str(quick_cache))
    a = recordings.dataset(P, progress=False)
    b = recordings.dataset(_with(P, tracker_noise_mm=2.0), progress=False)
    moved = ["hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged"]
    same = [c for c in a.columns if c not in moved]
    pd.testing.assert_frame_equal(a[same], b[same])
    d = (b["hook_x"] - a["hook_x"]).to_numpy() * P.warp.frame_width_m * 1000
    assert 1.5 < np.std(d) < 2.5                              # 2 mm on tracked frames (held frames carry the last one)
    np.testing.assert_array_equal(b["hook_engaged"], Warp(P.warp).engaged(b["hook_x"].to_numpy(), b["hook_y"].to_numpy()))
    again = recordings.dataset(_with(P, tracker_noise_mm=2.0), progress=False)
    pd.testing.assert_frame_equal(again, b)                   # seeded per clip: the same noise every time


# --- the grid's tables -----------------------------------------------------------------------------
def test_the_reduced_grid_is_the_stated_one():
    pv = S.variant_params(params.load("paper"), "same_turn")
    s = pv.sensitivity
    assert pv.assumptions.loops == "same_turn" and pv.assumptions.start_pair == "cycle"
    assert (pv.recordings.n_clips, pv.sim.episodes, pv.train.seeds, pv.train.max_train_windows) == \
        (s.clips, s.sim_episodes, (0,), s.train_windows)
    assert pv.experiments.models == s.models
    sp = S.specs(S.variant_params(P, "baseline"), _toy_table())
    assert set(sp["table4"]) == {(r,) for r in P.experiments.regimes}
    assert all(k[1] == "full" for k in sp["table3"])          # quick: no regime's ablations
    assert S.applies(P) is None
    assert "recorded clips" in S.applies(params.load("quick", {"recordings.clips_dir": "x"}))


def _toy_table():
    from rugbot import toy
    return toy.frame_table(n_sim=4, n_real=(3, 1, 2), frames=120, noise=0.6, seed=1)


def _long(rows):
    return pd.DataFrame(rows, columns=["variant", "section", "claim", "paper", "ours", "holds"])


def test_categories_and_flips_are_read_from_the_verdicts():
    long = _long([
        ("baseline", "T", "a", "1", "0.9", "yes"), ("v1", "T", "a", "1", "0.8", "yes"), ("v2", "T", "a", "1", "0.7", "yes"),
        ("baseline", "T", "b", "1", "0.1", "no"), ("v1", "T", "b", "1", "0.9", "yes"), ("v2", "T", "b", "1", "0.2", "no"),
        ("baseline", "T", "c", "1", "0.1", "no"), ("v1", "T", "c", "1", "0.2", "no"), ("v2", "T", "c", "1", "0.3", "no"),
        ("baseline", "T", "d", "x", "87%", "not judged"), ("v1", "T", "d", "x", "80%", "not judged"),
    ])
    w = S.wide(long).set_index("claim")
    assert w.loc["a", "category"] == S.ROBUST and w.loc["b", "category"] == S.DEPENDENT
    assert w.loc["c", "category"] == S.FAILS and w.loc["d", "category"] == "not judged"
    assert w.loc["d", "v2"] == "—" and w.loc["b", "v1"] == "yes (0.9)"
    f = S.flips(long)
    assert list(zip(f["variant"], f["claim"])) == [("v1", "b")] and f["varied"].iloc[0] == "yes (0.9)"
    assert S.summary(long) == {S.ROBUST: ["T: a"], S.DEPENDENT: ["T: b"], S.FAILS: ["T: c"]}
    # against the full run's verdicts: where the grid's baseline says otherwise, the grid cannot speak for the claim
    s = S.summary(long, {("T", "a"): "no", ("T", "b"): "no", ("T", "c"): "no", ("T", "d"): "not judged"})
    assert s[S.GRID_DIFFERS] == ["T: a (full run: no; grid: yes)"] and s[S.DEPENDENT] == ["T: b"] and s[S.ROBUST] == []
    import matplotlib
    matplotlib.use("Agg")
    fig = S.plot(long)
    assert len(fig.axes[0].get_yticklabels()) == 4
