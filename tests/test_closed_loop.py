"""Closed loop in simulation (issue 32): the robot executed one instance at a time, faults and their
ground truth, the supervisors, and the refusals."""
import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from rugbot import beyond, closed_loop as C, params, runs
from rugbot.sim import episode as E
from rugbot.taxonomy import SubAction as A


def quiet(**extra):
    """The quick profile with the arm's placement error and the recording noise off."""
    return params.load("quick", {"closed_loop.joint_noise_rad": 0.0, "sim.feature_noise": 0.0, **extra})


@pytest.fixture(scope="module")
def ctx():
    return C.context(quiet())


def test_no_faults_and_the_oracle_give_the_scripted_episode_frame_for_frame(ctx):
    p = ctx.params
    scripted = E.simulate(E.Context(p), 1, 0)                 # the simulator's own episode 1 (base 0: its seed stream)
    open_loop = C.run_episode(ctx, 1, C.OpenLoop(), faults=False, base=0, keep_cell=True)
    oracle = C.run_episode(ctx, 1, C.Oracle(), faults=False, base=0, keep_cell=True)
    x = scripted.table.drop(columns=["frame", "label"]).to_numpy(np.float32)
    for r in (open_loop, oracle):
        assert r.frames == len(scripted.table)
        np.testing.assert_allclose(r.cell.features(), x, atol=1e-6)
        np.testing.assert_allclose(r.cell.tip, scripted.tip, atol=1e-12)
        assert r.knots_tied == r.n_knots and not any(i.redo for i in r.instances)
    np.testing.assert_array_equal(C.commanded(open_loop), scripted.labels)


@pytest.mark.parametrize("kind,label", [("loop_miss", A.LOOP_R), ("yarn_drop", A.PULL), ("stall", A.LOOP_L)])
def test_each_fault_fails_its_knot_and_the_oracle_redoes_it_to_a_tied_knot(ctx, kind, label):
    plan = C.Cell(ctx, ctx.params, 0).plan
    slot = next(i for i, s in enumerate(plan) if s.label == label)
    faults = {(slot, 0): C.Fault(kind, 0.5)}
    opened = C.run_episode(ctx, 0, C.OpenLoop(), fault_plan=faults)
    bad = opened.instances[slot]
    assert not bad.ok and bad.fault.kind == kind and bad.why.startswith(label.name)
    assert opened.knots_tied == opened.n_knots - 1                 # that knot, and only it, is not tied
    assert all(i.ok for i in opened.instances if i.slot != slot)
    fixed = C.run_episode(ctx, 0, C.Oracle(), fault_plan=faults)
    redone = [i for i in fixed.instances if i.redo]
    assert [(i.slot, i.fault.kind) for i in redone] == [(slot, kind)]
    assert fixed.knots_tied == fixed.n_knots and fixed.frames > opened.frames
    again = [i.label for i in fixed.instances if i.attempt == 1]
    # a dropped yarn is tied again from GRASP; anything else is redone by itself
    assert again == ([A.GRASP, A.LOOP_R, A.LOOP_L, A.PULL] if kind == "yarn_drop" else [label])


def test_faults_are_drawn_per_instance_and_attempt_the_same_for_every_supervisor():
    p = params.load("quick", {"closed_loop.fault_rates.loop_miss": 1.0, "closed_loop.fault_rates.stall": 0.0,
                              "closed_loop.fault_rates.yarn_drop": 0.0})
    assert C.draw_fault(p, 3, 1, 0, A.LOOP_R).kind == "loop_miss"
    assert C.draw_fault(p, 3, 0, 0, A.GRASP) is None               # a loop fault never strikes a GRASP
    q = params.load("quick")
    draws = [C.draw_fault(q, i, 2, 0, A.LOOP_L) for i in range(200)]
    assert draws == [C.draw_fault(q, i, 2, 0, A.LOOP_L) for i in range(200)]
    rate = np.mean([d is not None for d in draws])
    assert 0.08 < rate < 0.32                                      # loop_miss 0.15 + stall 0.05 of the rest


def sim_table(p, n: int = 7) -> pd.DataFrame:
    """A small frame table of simulated episodes: 4 as the sim split, the rest as real train / val / test."""
    ctx = E.Context(p)
    parts = []
    for i, (domain, split) in enumerate([("sim", "train")] * 4 + [("real", "train"), ("real", "val"), ("real", "test")][:n - 4]):
        t = E.simulate(ctx, i, 0).table
        t.insert(0, "split", split)
        t.insert(0, "episode", f"ep_{i:03d}")
        t.insert(0, "source", "sim" if domain == "sim" else "surrogate")
        t.insert(0, "domain", domain)
        parts.append(t)
    cols = ["domain", "source", "episode", "frame", "split", "label"]
    t = pd.concat(parts, ignore_index=True)
    return t[cols + [c for c in t.columns if c not in cols]]


@pytest.fixture(scope="module")
def toy_store(tmp_path_factory):
    """A LogReg-window run of the quick profile trained on a few simulated episodes, in its own cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RUGBOT_CACHE", str(tmp_path_factory.mktemp("cl-cache")))
        p = quiet()
        table = sim_table(params.load("quick"))
        r = runs.run(runs.make_spec(p, table, "logreg_window", "mixed", "full"), table, progress=False)
        yield p, table, r, beyond.fit_decoder(table), mp


def test_the_supervisor_never_reads_a_future_frame(ctx, toy_store):
    p, _, r, decoder, _ = toy_store
    faults = {(1, 0): C.Fault("stall", 0.4), (3, 0): C.Fault("yarn_drop")}
    seen = []
    for dec in (None, decoder):
        live = C.run_episode(ctx, 0, C.from_run(r, "robot", p, dec, threshold=0.6), fault_plan=faults)
        ends = [i.end for i in live.instances if i.label in C.JUDGED]
        seen += [i.redo for i in live.instances if i.label in C.JUDGED]

        class Poisoned(C.Cell):
            """Every frame after the decision the supervisor made on the clean stream is NaN."""

            def __init__(self, *a, cut=None, **k):
                super().__init__(*a, **k)
                self.cuts = cut

            def features(self):
                x = super().features()
                start = self.n - sum(len(st) for st in self._pending[0])    # the instance being judged starts here
                x[min(e for e in self.cuts if e >= start) + 1:] = np.nan
                return x

        cell = Poisoned(ctx, ctx.params, 0, cut=ends)
        again = C.run_episode(ctx, 0, C.from_run(r, "robot", p, dec, threshold=0.6), fault_plan=faults, cell=cell)
        assert [(i.slot, i.attempt, i.redo, i.end) for i in again.instances] == \
               [(i.slot, i.attempt, i.redo, i.end) for i in live.instances]
        # and a poisoned frame it does read is refused by name
        early = Poisoned(ctx, ctx.params, 0, cut=[e - 3 for e in ends])
        with pytest.raises(C.SensorError, match=r"frame \d+: non-finite hook_x"):
            C.run_episode(ctx, 0, C.from_run(r, "robot", p, dec, threshold=0.6), fault_plan=faults, cell=early)
    assert any(seen) and not all(seen)          # both decisions were made: redo at the time-out, and go on early


def test_a_supervisor_is_refused_for_a_run_not_stored_or_trained_on_other_features(toy_store):
    p, table, r, decoder, _ = toy_store
    with pytest.raises(C.ClosedLoopError, match=r"run conv1d/mixed/full/seed0 \([0-9a-f]+\) is not in the run store"):
        C.classifier(p, table, "conv1d", "robot", True, decoder)
    with pytest.raises(C.ClosedLoopError) as e:
        C.from_run(r, "observer", p)
    msg = str(e.value)
    assert "\n" not in msg and "logreg_window/mixed/full/seed0" in msg
    assert "trained on hook_x, hook_y, hook_vx" in msg and "j4_wrist_roll" in msg.split(";")[0]
    assert msg.endswith("the observer sensor gives hook_x, hook_y, hook_vx, hook_vy, hook_engaged")
    with pytest.raises(C.ClosedLoopError, match="sensor 'camera'"):
        C.from_run(r, "camera", p)


def test_the_threshold_is_the_best_youden_j_on_validation():
    val = pd.DataFrame({"supervisor": "m", "judged": True,
                        "ok": [True] * 6 + [False] * 4,
                        "score": [0.9, 0.95, 0.8, 0.85, 0.99, 0.3, 0.1, 0.2, 0.6, 0.95]})
    t = C.choose_thresholds(val, (0.25, 0.5, 0.7, 0.9)).iloc[0]
    # < 0.7 catches 3 of 4 failures and 1 of 6 correct: J = 0.75 - 0.167, the best of the four
    assert t["threshold"] == 0.7 and t["val recall"] == 0.75 and abs(t["val false-redo rate"] - 1 / 6) < 1e-12


def test_the_knot_ledger_ties_a_knot_only_through_grasp_wraps_pull_and_beat():
    def inst(label, ok=True, dropped=False):
        return C.Instance(0, label, 0, 0, 0, 0, 1, None, 0, ok=ok, dropped=dropped)

    led = C.KnotLedger()
    for a in (A.GRASP, A.LOOP_R, A.LOOP_L, A.PULL, A.BEAT):
        led.apply(inst(a))
    assert led.tied
    led = C.KnotLedger()
    for i in (inst(A.GRASP), inst(A.LOOP_R), inst(A.LOOP_L, ok=False), inst(A.PULL), inst(A.BEAT)):
        led.apply(i)
    assert not led.tied                                       # a wrap missing: PULL draws nothing tight
    led = C.KnotLedger()
    for i in (inst(A.GRASP), inst(A.LOOP_R), inst(A.LOOP_L), inst(A.PULL, ok=False, dropped=True),
              inst(A.LOOP_R), inst(A.LOOP_L), inst(A.PULL), inst(A.BEAT)):
        led.apply(i)
    assert not led.tied                                       # the yarn is gone: wrapping again without a GRASP ties nothing


def test_at_the_training_datas_joint_noise_the_knot_is_never_done_right():
    """Why the closed loop has its own, small placement error: at sim.joint_noise_rad the knot's
    millimetre tolerances are missed, at closed_loop.joint_noise_rad they are met."""
    t = C.placement(params.load("quick", {"sim.feature_noise": 0.0}), 1).set_index("rad")
    small, large = params.load("quick").closed_loop.joint_noise_rad, params.load("quick").sim.joint_noise_rad
    done = {r: tuple(map(int, t.loc[r, "instances done right"].split("/"))) for r in (small, large)}
    assert done[small][0] == done[small][1] > 0 and t.loc[small, "knots tied"] == "2/2"
    assert done[large][0] < done[large][1] / 2 and t.loc[large, "knots tied"] == "0/2"


def test_notebook_11s_imports_render_headless_without_the_makefiles_environment():
    """Notebook 11 imports rugbot.closed_loop first, whose robot imports mujoco: a person who runs it
    outside make (no MUJOCO_GL in the environment) still gets its episode video rendered headless."""
    code = ("import json\n"
            "from rugbot import closed_loop as C, params\n"                # notebook 11's first import
            "from rugbot.sim import episode as E\n"
            "from rugbot.sim.render import Renderer\n"                      # the video's renderer (closed_loop.show)
            "ctx = C.context(params.load('quick'))\n"
            "img = Renderer(ctx, 64, 48).frame(E.simulate(ctx, 0), 0, 'wide', yarn_on=False)\n"
            "print(json.dumps([list(img.shape), float(img.std())]))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    shape, sd = json.loads(out.stdout.splitlines()[-1])
    assert shape == [48, 64, 3] and sd > 1                              # a picture, not a blank frame
