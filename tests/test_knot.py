"""One choreography, two performers: the robot and the person both execute rugbot.knot."""
import dataclasses

import numpy as np
import pytest

from rugbot import knot, params
from rugbot.knot import KNOT, ChoreographyError
from rugbot.recordings import surrogate
from rugbot.sim import table
from rugbot.sim.episode import Context, simulate
from rugbot.taxonomy import SubAction

P = params.load("quick")


def _quiet(p: params.Params) -> params.Params:
    """Every source of noise off, in both performers' params."""
    d = p.model_dump(mode="json")
    d["sim"].update(joint_noise_rad=0.0, feature_noise=0.0, duration_jitter=0.0)
    d["recordings"]["surrogate"].update(tempo_sigma=0.0, hesitation_prob=0.0, redo_loop_prob=0.0)
    return params.Params.model_validate(d)


Q = _quiet(P)
STILL = surrogate.Human(duration_sigma=0.0, via_scatter=0.0, tremor_amp_m=0.0)


def robot_paths(k=KNOT, index=0):
    """(label, pair, tip path relative to the thread plane) per sub-action of one noiseless episode."""
    ctx = Context(Q, knot=k)
    ep = simulate(ctx, index, 0)
    seg = ep.segment_of_frame()
    return [(s.label, s.pair, ep.tip[seg == i] - [0, 0, ctx.scene.warp_z]) for i, s in enumerate(ep.segments)]


def person_paths(k=KNOT, index=0, rate=200):
    """The same for the noiseless person, sampled at ``rate`` Hz."""
    d = surrogate.Demonstrator(Q.recordings, Q.warp, np.random.default_rng(0), STILL, knot=k, index=index)
    segs, _ = d.timeline()
    n = int(np.ceil(segs[-1].t1 * rate))
    tip, *_ = d.poses(segs, n, rate)
    t = np.arange(n) / rate
    return [(s.label, s.pair, tip[(t >= s.t0) & (t < s.t1)] - [0, 0, d.scene.thread_z]) for s in segs]


def _miss(path, via, pair, k=KNOT):
    return float(np.linalg.norm(path - k.world(via, Q.warp, pair, 0.0), axis=1).min())


@pytest.fixture(scope="module")
def both():
    return robot_paths(), person_paths()


def test_both_performers_tie_the_same_run(both):
    r, h = both
    assert [(int(a), p) for a, p, _ in r] == [(int(a), p) for a, p, _ in h]
    assert r[0][0] == SubAction.GRASP and r[-1][0] == SubAction.RESET


def test_noiseless_performers_pass_every_point_within_its_tolerance_and_agree(both):
    for (a, pair, rp), (_, _, hp) in zip(*both):
        vias = KNOT.vias(a, Q.warp)
        for v in vias:
            assert _miss(rp, v, pair) <= v.tol_m, (SubAction(a).name, v.name, "robot")
            assert _miss(hp, v, pair) <= v.tol_m, (SubAction(a).name, v.name, "person")
        # from the first point on (how each reaches it from the previous sub-action is its own), the two paths
        # lie on average within the sub-action's tolerance of each other
        start = lambda path: path[int(np.argmin(np.linalg.norm(path - KNOT.world(vias[0], Q.warp, pair, 0.0), axis=1))):]  # noqa: E731
        r, h = start(rp), start(hp)
        d_rh = np.mean([np.linalg.norm(h - x, axis=1).min() for x in r])
        d_hr = np.mean([np.linalg.norm(r - x, axis=1).min() for x in h])
        assert max(d_rh, d_hr) <= max(v.tol_m for v in vias), (SubAction(a).name, d_rh, d_hr)


def test_moving_one_point_moves_both_performers(both):
    moved = dataclasses.replace(KNOT, feeder_v=KNOT.feeder_v + 0.015)   # the yarn presented 15 mm farther out
    point = next(v for v in moved.vias(SubAction.GRASP, Q.warp) if v.name == "at the feeder")
    old = next(v for v in KNOT.vias(SubAction.GRASP, Q.warp) if v.name == point.name)
    for before, after in ((both[0], robot_paths(moved)), (both[1], person_paths(moved))):
        for (a, pair, p0), (_, _, p1) in zip(before, after):
            if a != SubAction.GRASP:
                continue
            assert _miss(p1, point, pair, moved) <= point.tol_m          # reaches the moved point
            assert _miss(p1, old, pair) > old.tol_m                         # and no longer passes the old one
            assert _miss(p0, old, pair) <= old.tol_m


def test_runs_have_the_same_length_in_both_domains():
    for name in params.PROFILES:
        p = params.load(name)
        d = surrogate.Demonstrator(p.recordings, p.warp, np.random.default_rng(0))
        assert d.n_knots() == p.sim.knots_per_episode, name


def test_start_pairs_cycle_through_the_warp():
    starts = [knot.start_pair(i, 8, 3) for i in range(12)]
    assert starts == [0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 5]
    with pytest.raises(ChoreographyError, match="does not fit"):
        knot.start_pair(0, 2, 3)


def test_a_point_outside_the_warp_box_is_refused_by_both_performers():
    bad = dataclasses.replace(KNOT, pull_length=0.12)    # PULL would draw the tails 12 cm, past the frame's near edge
    with pytest.raises(ChoreographyError, match=r"PULL point 2 'knot tight' at pair 0 lies outside the warp-frame box"):
        surrogate.Demonstrator(Q.recordings, Q.warp, np.random.default_rng(0), knot=bad)
    with pytest.raises(ChoreographyError, match=r"PULL point 2 'knot tight'"):
        Context(Q, knot=bad).lib


def test_a_bad_choreography_stops_the_surrogate_before_any_clip(monkeypatch, tmp_path):
    from rugbot import recordings
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path))
    monkeypatch.setattr(knot, "KNOT", dataclasses.replace(KNOT, rest_v=-0.2))   # the rest 20 cm toward the weaver
    with pytest.raises(recordings.RecordingsError, match=r"surrogate: knot: RESET point 1 'at the hook rest' lies outside"):
        recordings.clips(P, progress=False)
    assert not list(tmp_path.rglob("*.mp4"))


def test_a_point_out_of_the_arms_reach_fails_before_any_episode():
    far = dataclasses.replace(KNOT, hop_w=0.45)          # ADVANCE lifted 45 cm: inside the box, beyond the SO-101
    with pytest.raises(table.SimDatasetError, match=r"ADVANCE point 0 'lifted off the row' at pair 0 unreachable"):
        table.check_choreography(P, far)


def test_choreography_table_and_path_lengths():
    t = KNOT.table(P.warp)
    assert set(t["sub-action"]) == {a.name for a in SubAction}
    assert (t["tolerance mm"] > 0).all() and t["why"].str.len().min() > 10
    assert all(knot.path_length_m(a, P.warp) > 0.02 for a in SubAction)
    assert KNOT.key(P.warp) != dataclasses.replace(KNOT, feeder_v=0.02).key(P.warp)
