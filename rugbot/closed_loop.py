"""Closed loop in simulation: a stored classifier as the knot FSM's sensor (paper §5.4 limitation 5,
§5.5's first future direction; notebook 11).

The simulated SO-101 (:mod:`rugbot.sim`) ties a run of knots, one commanded primitive instance at a
time. A *supervisor* watches the recorded frames (20 fps) and, after each instance, decides whether
the next may start or the instance must be redone. Faults are injected by seeded, named options,
and ground truth says, from the knot's tolerances (:mod:`rugbot.knot`), whether each knot was tied.

**Episodes.** Episode ``i`` plans as the simulator's episodes do (:func:`rugbot.sim.episode.plan`),
from its own random stream (index ``EPISODE_BASE + i``, apart from the training episodes), with
``closed_loop.joint_noise_rad`` as the arm's placement error. Each instance is rolled out under
physics from the state the previous one left (``mujoco.rollout``, state carried over), so an
episode whose supervisor never intervenes is, frame for frame, the scripted episode.

**Faults** (``closed_loop.fault_rates``; drawn per instance and attempt, the same for every
supervisor, so all are compared on the same faults):

* ``loop_miss`` (LOOP_R, LOOP_L): the whole loop is placed ``loop_miss_m`` outside its thread --
  the hook misjudges where the thread is (a thread pushed aside by the last knot); the wrap goes
  round nothing;
* ``yarn_drop`` (PULL): the gripper opens as PULL starts -- a release sent early -- so the tails
  are not drawn and the yarn is lost: the knot must be tied again from GRASP;
* ``stall`` (GRASP .. BEAT): the set-points freeze at a phase in ``stall_phase`` for the rest of
  the instance -- the servo's overload cut-out, e.g. the yarn snagging -- so its later points are
  never reached.

**Ground truth** (:func:`instance_verdict`, :class:`KnotLedger`). An instance is done right when
the hook tip passes within each of its points' tolerances (``Via.tol_m``) and the gripper holds
the yarn from GRASP through PULL. A knot is tied when a held yarn was wrapped round both threads,
drawn tight by PULL and beaten; a drop loses the yarn and its wraps.

**The classifier supervisor's policy.** The sensor is the robot's (all 13 features) or an
observer's (x, y, vx, vy, engaged: what an overhead camera gives); the model must have been
trained on exactly those features. The model's window is centred, so frame u's class is known at
frame u + k (k = half the window): each decision at frame t reads frames <= t only. Per frame the
class is the raw argmax, or the causal FSM filter's (:meth:`rugbot.decoding.FsmDecoder.forward`,
restarted at every redo, since a redo is a transition the knot's FSM does not have). Only the
knot's own sub-actions (GRASP .. BEAT) are judged; ADVANCE and RESET go on when their motion ends.
When an instance's motion ends the arm holds still, and at every frame the supervisor computes the
share of the instance's frames recognised as the commanded sub-action; when it reaches the
threshold the next instance starts; when it has not after ``k + wait_frames`` frames, the instance
is redone -- a PULL from GRASP (a PULL not recognised may have lost its yarn), anything else by
itself -- up to ``max_attempts`` attempts. The threshold is chosen per supervisor on the
validation episodes (:func:`choose_thresholds`: best Youden J, fail-detection against the ground
truth; the scored episodes are others).

**The reference supervisors.** *Open loop*: the script, every fault unnoticed. *Oracle*: the
ground truth at the end of each instance's motion; it redoes a failed instance at once, from
GRASP when the yarn was lost.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.features import FEATURE_NAMES, ablation_mask
from rugbot.params import Params
from rugbot.progress import bar
from rugbot.sim import episode as E
from rugbot.sim.primitives import GRIP_CLOSED, GRIP_OPEN
from rugbot.taxonomy import NAMES, SubAction
from rugbot.windows import Windows, window_index

A = SubAction
JUDGED = (A.GRASP, A.LOOP_R, A.LOOP_L, A.PULL, A.BEAT)          # the knot's own sub-actions
FAULT_KINDS = {"loop_miss": (A.LOOP_R, A.LOOP_L), "yarn_drop": (A.PULL,), "stall": JUDGED}
SENSORS = {"robot": "full", "observer": "shared_only"}             # sensor setting -> the features' ablation
EPISODE_BASE = 1_000_000                                           # closed-loop episode indices
VAL_BASE = 500_000                                                  # ... validation episodes after this offset
DROP_OPEN_PHASE = 0.25                                              # yarn_drop: the jaw is open a quarter into PULL


class ClosedLoopError(RugbotError, ValueError):
    """A supervisor that cannot run; ``str()`` names the run and the features."""


class SensorError(RugbotError, ValueError):
    """A frame the supervisor cannot read; ``str()`` names the frame and the feature."""


# --------------------------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class Fault:
    kind: str                 # a key of FAULT_KINDS
    phase: float = 0.0        # stall: the fraction of the motion after which the set-points freeze


def draw_fault(params: Params, index: int, slot: int, attempt: int, label: SubAction,
               base: int = EPISODE_BASE) -> Fault | None:
    """The fault of episode ``index``'s instance ``slot`` (a ``label``) at its ``attempt``: drawn from
    the episode's own stream, so every supervisor meets the same faults."""
    cp = params.closed_loop
    rng = np.random.default_rng(np.random.SeedSequence([params.seed, base + index, 17, slot, attempt]))
    for kind, labels in FAULT_KINDS.items():
        u = rng.uniform()
        if label in labels and u < getattr(cp.fault_rates, kind):
            return Fault(kind, float(rng.uniform(*cp.stall_phase)) if kind == "stall" else 0.0)
    return None


# --------------------------------------------------------------------------------------- the robot
@dataclass
class Instance:
    """One commanded execution of a sub-action, and what came of it."""

    slot: int                 # its place in the episode's plan
    label: SubAction
    pair: int
    knot: int                 # which knot of the run (-1: not a knot's sub-action)
    attempt: int
    start: int                # first frame
    motion_end: int           # frame after its motion (the arm holds still from here)
    fault: Fault | None
    onset: int                # frame the fault struck (start if none)
    end: int = -1             # the decision frame (inclusive; the next instance starts after it)
    ok: bool = True           # ground truth: done right
    why: str = ""
    redo: bool = False        # the supervisor redid it
    dropped: bool = False     # ground truth: the yarn was lost in it
    score: float = float("nan")   # a classifier supervisor's recognition share at its decision


class Cell:
    """One closed-loop episode's robot under physics, one commanded instance at a time."""

    def __init__(self, ctx: E.Context, params: Params, index: int, base: int = EPISODE_BASE):
        self.ctx, self.p, self.index = ctx, params, index
        sc, m = ctx.scene, ctx.scene.model
        rng = E.rng_for(params.seed, base + index, 0)
        self.start_pair, self.plan = E.plan(params, rng, index)
        q0 = ctx.lib.rest + rng.normal(0.0, params.sim.joint_noise_rad, 5)
        self._redo_rng = np.random.default_rng(np.random.SeedSequence([params.seed, base + index, 23]))
        self._noise_rng = np.random.default_rng(np.random.SeedSequence([params.seed, base + index, 29]))
        self._noise = np.zeros((0, E.NOISE_COLUMNS))
        self.q, self.g = q0, GRIP_CLOSED                 # the set-point the next instance starts from
        d = ctx.data
        mujoco.mj_resetData(m, d)
        d.qpos[sc.qadr] = np.concatenate([q0, [GRIP_CLOSED]])
        d.ctrl[:] = np.clip(np.concatenate([q0, [GRIP_CLOSED]]), m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1])
        mujoco.mj_forward(m, d)
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state = np.empty(mujoco.mj_stateSize(m, self._spec))
        mujoco.mj_getState(m, d, self.state, self._spec)
        self.tip = np.zeros((0, 3))
        self.base = np.zeros((0, 3))
        self.jaw = np.zeros((0, 3))
        self.qpos = np.zeros((0, m.nq))
        self.segments: list[E.Segment] = []
        self._pending = None

    @property
    def n(self) -> int:
        return len(self.tip)

    def execute(self, seg: E.Segment, fault: Fault | None) -> tuple[int, int]:
        """Roll out ``seg`` (with ``fault``); returns the frame where its motion ends and the fault's onset
        frame. The frames stay tentative until :meth:`commit`; :meth:`hold` adds frames held still."""
        ctx, sc = self.ctx, self.ctx.scene
        m = sc.model
        rows, q_end, g_end = E.segment_controls(ctx, seg, self.q, self.g)
        onset = self.n
        if fault is not None and fault.kind == "stall":
            f = max(1, int(round(fault.phase * seg.frames)))
            r = f * ctx.steps_per_frame - 1
            rows[r + 1:] = rows[r]
            q_end, g_end = rows[r, :5].copy(), float(rows[r, 5])
            onset = self.n + f
        elif fault is not None and fault.kind == "yarn_drop":
            n = len(rows)
            ramp = np.clip(np.arange(1, n + 1) / (DROP_OPEN_PHASE * n), 0.0, 1.0)
            rows[:, 5] = rows[:, 5] + ramp * (GRIP_OPEN - rows[:, 5])
            g_end = GRIP_OPEN
        rows = np.clip(rows, m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1])
        self._pending = ([], seg, q_end, g_end, rows[-1])
        self._roll(rows, self.state)
        return self.n - (len(rows) // ctx.steps_per_frame) + seg.frames, onset

    def hold(self, frames: int) -> None:
        """Hold the arm still at the instance's last set-point for ``frames`` more (tentative) frames."""
        states, _, _, _, last = self._pending
        self._roll(np.repeat(last[None], frames * self.ctx.steps_per_frame, axis=0), states[-1][-1])

    def _roll(self, rows: np.ndarray, state0: np.ndarray) -> None:
        m, spf = self.ctx.scene.model, self.ctx.steps_per_frame
        state, sens = mujoco.rollout.rollout(m, self.ctx.data, state0, rows[None])
        idx = np.arange(spf - 1, len(rows), spf)
        st, sn = state[0, idx], sens[0, idx]
        self._pending[0].append(st)
        self.tip = np.vstack([self.tip, sn[:, 0:3]])
        self.base = np.vstack([self.base, sn[:, 3:6]])
        self.jaw = np.vstack([self.jaw, sn[:, 6:9]])
        self.qpos = np.vstack([self.qpos, st[:, 1:1 + m.nq]])

    def commit(self, end: int) -> None:
        """Keep the tentative frames up to ``end`` (inclusive); the next instance starts from there."""
        states, seg, q_end, g_end, _ = self._pending
        st = np.concatenate(states)
        first = self.n - len(st)
        keep = end + 1
        self.tip, self.base, self.jaw, self.qpos = (a[:keep] for a in (self.tip, self.base, self.jaw, self.qpos))
        self.state = st[keep - first - 1].copy()
        self.q, self.g = q_end, g_end
        self.segments.append(replace(seg, frames=keep - first))
        self._pending = None

    def features(self) -> np.ndarray:
        """(n, 13) float32: the 13 features of every frame so far (tentative ones included), with the
        recording noise (``sim.feature_noise``) drawn once per frame."""
        n = self.n
        if len(self._noise) < n:
            extra = n - len(self._noise) + 1000
            s = self.p.sim.feature_noise
            self._noise = np.vstack([self._noise, self._noise_rng.normal(0.0, s, (extra, E.NOISE_COLUMNS)) if s > 0
                                     else np.zeros((extra, E.NOISE_COLUMNS))])
        return E.features_with_noise(self.ctx.scene, self.tip, self.base, self.qpos, self._noise[:n])

    def gripper_open(self, a: int, b: int) -> np.ndarray:
        """The gripper's true opening 0 (closed) .. 1 over frames a..b-1 (no noise)."""
        sc = self.ctx.scene
        lo, hi = sc.joint_range[5]
        return np.clip((self.qpos[a:b, sc.qadr[5]] - lo) / (hi - lo), 0.0, 1.0)

    def redo_segment(self, seg: E.Segment) -> E.Segment:
        """A fresh instance of ``seg``: its own duration jitter and joint offset (from the redo stream)."""
        s = self.p.sim
        base = getattr(s.durations_s, E.DURATION_KEYS[seg.label])
        dur = base * self._redo_rng.uniform(1 - s.duration_jitter, 1 + s.duration_jitter)
        return E.Segment(seg.label, seg.pair, max(2, int(round(dur * s.fps))),
                         self._redo_rng.normal(0.0, s.joint_noise_rad, 5))


# ------------------------------------------------------------------------------------ ground truth
def instance_verdict(cell: Cell, inst: Instance) -> tuple[bool, str, bool]:
    """(done right, why not, yarn dropped) of ``inst``, from the true hook tip and gripper over its frames."""
    ctx, p = cell.ctx, cell.p
    a, b = inst.start, inst.end + 1
    tip = cell.tip[a:b]
    dropped = False
    if inst.label in (A.LOOP_R, A.LOOP_L, A.PULL):
        g = cell.gripper_open(a, b)
        if g.max() >= p.sim.gripper_closed_below:
            dropped = True
    for v in ctx.knot.vias(inst.label, p.warp):
        w = ctx.knot.world(v, p.warp, inst.pair, ctx.scene.warp_z)
        dist = float(np.linalg.norm(tip - w, axis=1).min())
        if dist > v.tol_m:
            return False, f"{inst.label.name}: '{v.name}' missed by {dist * 1000:.1f} mm (tolerance {v.tol_m * 1000:.0f} mm)", dropped
    if dropped:
        return False, f"{inst.label.name}: the gripper opened (the yarn was dropped)", True
    if inst.label == A.GRASP and cell.gripper_open(b - 1, b)[0] >= p.sim.gripper_closed_below:
        return False, "GRASP: the yarn is not held at its end", False
    return True, "", False


@dataclass
class KnotLedger:
    """What the yarn of one knot has been through (ground truth of whether it is tied)."""

    held: bool = False
    wraps: set = field(default_factory=set)
    tight: bool = False
    beaten: bool = False

    def apply(self, inst: Instance) -> None:
        a = inst.label
        if inst.dropped and self.held and not self.tight:
            self.held, self.wraps = False, set()
        if not inst.ok:
            return
        if a == A.GRASP:                       # a fresh piece of yarn (any earlier one is pulled out)
            self.held, self.wraps, self.tight, self.beaten = True, set(), False, False
        elif a in (A.LOOP_R, A.LOOP_L) and self.held and not self.tight:
            self.wraps.add(a)
        elif a == A.PULL and self.held and self.wraps == {A.LOOP_R, A.LOOP_L}:
            self.tight = True
        elif a == A.BEAT and self.tight:
            self.beaten = True

    @property
    def tied(self) -> bool:
        return self.tight and self.beaten


# ------------------------------------------------------------------------------------- supervisors
class Supervisor:
    """Decides, after each instance's motion, whether the next may start (see the module docstring)."""

    name = "supervisor"

    def begin_episode(self, cell: Cell) -> None:
        pass

    def begin(self, inst: Instance) -> None:
        """A new instance is commanded (a redo when ``inst.attempt`` > 0)."""

    def redo_from_grasp(self, inst: Instance) -> bool:
        """Whether a redo of ``inst`` starts the knot again from GRASP: a PULL that failed may have lost its yarn."""
        return inst.label == A.PULL

    def judge(self, cell: Cell, inst: Instance) -> tuple[bool, int]:
        """(redo?, decision frame) for ``inst``, whose motion is recorded (to wait, it holds the arm: ``cell.hold``)."""
        raise NotImplementedError


class OpenLoop(Supervisor):
    name = "open loop"

    def judge(self, cell, inst):
        return False, inst.motion_end - 1


class Oracle(Supervisor):
    """Ground truth at the end of the motion: redo exactly the instances done wrong."""

    name = "oracle"

    def judge(self, cell, inst):
        inst.end = inst.motion_end - 1
        ok, _, _ = instance_verdict(cell, inst)
        return (not ok), inst.motion_end - 1

    def redo_from_grasp(self, inst):
        return inst.dropped


class Classifier(Supervisor):
    """A stored model's causal classes (raw or FSM-filtered) as the sensor of the knot FSM."""

    def __init__(self, model, width: int, ablation: str, name: str, decoder=None, threshold: float | None = None,
                 wait_frames: int = 10):
        self.model, self.width, self.k = model, int(width), int(width) // 2
        self.mask = ablation_mask(ablation)
        self.name, self.decoder, self.threshold = name, decoder, threshold
        self.wait = self.k + int(wait_frames)
        self.filtered = decoder is not None

    def begin_episode(self, cell):
        self.fed = 0                     # frames whose class is known (fed to the filter)
        self.read = 0                    # frames read so far (checked finite)
        self.alpha = None
        self.reset_at = -1
        self._redo_pending = False
        self.cls = np.zeros(0, np.int64)         # the class of every fed frame
        self.belief = np.zeros((0, 7))           # filter posterior (raw: the model's probabilities)

    def begin(self, inst):
        if self._redo_pending:           # the first frame after a redo decision: the filter starts afresh
            self.reset_at = inst.start
        self._redo_pending = False

    def _read(self, x: np.ndarray, t: int) -> None:
        """Read frames up to t (inclusive), refusing a non-finite one by name."""
        if t < self.read:
            return
        seg = x[self.read:t + 1]
        bad = ~np.isfinite(seg)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise SensorError(f"{self.name}: frame {self.read + r}: non-finite {FEATURE_NAMES[c]}")
        self.read = t + 1

    def _proba(self, x: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """Model probabilities of the windows centred on frames lo..hi-1, each from frames <= centre + k."""
        n_avail = hi + self.k                    # frames these windows may read
        idx = window_index(np.zeros(n_avail, np.int64), self.width)[lo:hi]
        xs = np.ascontiguousarray(x[:n_avail] * self.mask[None, :], dtype=np.float32)
        ok = np.isfinite(xs[idx]).all(axis=(1, 2))
        out = np.full((hi - lo, 7), np.nan)
        if ok.any():
            out[ok] = self.model.predict_proba(Windows(xs, idx[ok]))
        return out

    def _feed(self, proba: np.ndarray) -> None:
        """Feed the classes of the next frames (in order), restarting the filter at a redo's first frame."""
        if not len(proba):
            return
        start = self.fed
        if self.filtered:
            parts, at = [], 0
            if start <= self.reset_at < start + len(proba):
                cut = self.reset_at - start
                if cut:
                    post, self.alpha = self.decoder.forward(proba[:cut], self.alpha)
                    parts.append(post)
                self.alpha, at = None, cut
            post, self.alpha = self.decoder.forward(proba[at:], self.alpha)
            parts.append(post)
            post = np.vstack(parts)
        else:
            post = proba
        self.belief = np.vstack([self.belief, post])
        self.cls = np.concatenate([self.cls, post.argmax(axis=1)])
        self.fed += len(proba)

    def score(self, inst: Instance, t: int) -> float:
        """Share of the instance's motion frames recognised as its sub-action, known at frame t."""
        known = self.cls[inst.start:min(inst.motion_end, t - self.k + 1)]
        return float((known == int(inst.label)).sum()) / (inst.motion_end - inst.start)

    def judge(self, cell, inst):
        first = inst.motion_end - 1                          # the motion's last frame: the first decision
        x = cell.features()
        self._read(x, first)
        self._feed(self._proba(x, self.fed, first - self.k + 1))
        s = inst.score = self.score(inst, first)
        if self.threshold is not None and s >= self.threshold:
            return False, first
        cell.hold(self.wait)                                 # the arm holds still while the supervisor looks
        x = cell.features()
        last = len(x) - 1
        lo = self.fed
        proba = self._proba(x, lo, last - self.k + 1)
        for t in range(first + 1, last + 1):
            self._read(x, t)
            u = t - self.k                                   # the frame whose class becomes known at t
            if u >= self.fed:
                self._feed(proba[self.fed - lo:u + 1 - lo])
            s = inst.score = self.score(inst, t)
            if self.threshold is not None and s >= self.threshold:
                return False, t
        # not recognised in time: redo (with no threshold -- while one is chosen -- it only keeps the score)
        self._redo_pending = self.threshold is not None
        return self._redo_pending, last


def classifier(params: Params, frame_table: pd.DataFrame, model: str, sensor: str, filtered: bool,
               decoder=None, threshold: float | None = None) -> Classifier:
    """The classifier supervisor of the mixed ``model`` trained on ``sensor``'s features, from the run
    store; ClosedLoopError naming the run and the features if it is not stored or reads other features."""
    from rugbot import runs

    if sensor not in SENSORS:
        raise ClosedLoopError(f"closed loop: sensor {sensor!r} (allowed: {', '.join(SENSORS)})")
    spec = runs.make_spec(params, frame_table, model, "mixed", SENSORS[sensor])
    r = runs.load(spec)
    if r is None:
        raise ClosedLoopError(f"closed loop: run {spec.label()} ({spec.key}) is not in the run store: "
                              f"train it first (grid.section_specs(params, frame_table, 'closed_loop'))")
    return from_run(r, sensor, params, decoder if filtered else None, threshold)


def from_run(r, sensor: str, params: Params, decoder=None, threshold: float | None = None) -> Classifier:
    """A classifier supervisor from stored run ``r``, refused when ``r`` reads other features than ``sensor`` gives."""
    s = r.spec
    label = f"{s['model']}/{s['regime']}/{s['ablation']}/seed{s['seed']}"
    want = SENSORS.get(sensor)
    if want is None:
        raise ClosedLoopError(f"closed loop: sensor {sensor!r} (allowed: {', '.join(SENSORS)})")
    if s["ablation"] != want:
        have = [f for f, on in zip(FEATURE_NAMES, ablation_mask(s["ablation"])) if on]
        give = [f for f, on in zip(FEATURE_NAMES, ablation_mask(want)) if on]
        raise ClosedLoopError(f"closed loop: run {label} ({r.key[:12]}) was trained on {', '.join(have)}; "
                              f"the {sensor} sensor gives {', '.join(give)}")
    name = f"{s['model']} {'FSM' if decoder is not None else 'raw'} ({sensor})"
    return Classifier(r.model(params.train.eval_batch_size), max(s["width"], 1), s["ablation"], name, decoder,
                      threshold, params.closed_loop.wait_frames)


# --------------------------------------------------------------------------------------- episodes
@dataclass
class EpisodeResult:
    index: int
    supervisor: str
    instances: list[Instance]
    knots_tied: int
    n_knots: int
    frames: int
    seconds: float
    cell: Cell | None = None


def context(params: Params) -> E.Context:
    """The simulator context of the closed loop: the sim at ``closed_loop.joint_noise_rad``."""
    return E.Context(closed_loop_params(params))


def closed_loop_params(params: Params) -> Params:
    return params.model_copy(update={"sim": params.sim.model_copy(update={"joint_noise_rad": params.closed_loop.joint_noise_rad})})


def knot_of_slot(plan: list[E.Segment]) -> list[int]:
    """Which knot of the run each planned instance belongs to (-1 for ADVANCE and RESET)."""
    out, k = [], 0
    for s in plan:
        out.append(k if s.label in JUDGED else -1)
        if s.label == A.BEAT:
            k += 1
    return out


def run_episode(ctx: E.Context, index: int, sup: Supervisor, faults: bool = True, base: int = EPISODE_BASE,
                fault_plan: dict | None = None, keep_cell: bool = False, cell: Cell | None = None) -> EpisodeResult:
    """One closed-loop episode under ``sup``. ``fault_plan`` ({(slot, attempt): Fault}) replaces the
    drawn faults (tests); ``faults=False`` injects none; ``cell`` is the episode's robot when given
    (it must be episode ``index``'s, fresh)."""
    t0 = time.perf_counter()
    p, cp = ctx.params, ctx.params.closed_loop
    cell = cell if cell is not None else Cell(ctx, p, index, base)
    sup.begin_episode(cell)
    plan = cell.plan
    knots = knot_of_slot(plan)
    n_knots = max(knots) + 1
    ledgers = [KnotLedger() for _ in range(n_knots)]
    attempts = [0] * len(plan)
    out: list[Instance] = []
    slot = 0
    while slot < len(plan):
        seg = plan[slot] if attempts[slot] == 0 else cell.redo_segment(plan[slot])
        if fault_plan is not None:
            fault = fault_plan.get((slot, attempts[slot]))
        else:
            fault = draw_fault(p, index, slot, attempts[slot], seg.label, base) if faults else None
        if fault is not None and fault.kind == "loop_miss":
            side = 1.0 if seg.label == A.LOOP_R else -1.0
            seg = replace(seg, shift_m=side * cp.loop_miss_m)
        judged = seg.label in JUDGED
        inst = Instance(slot, seg.label, seg.pair, knots[slot], attempts[slot], cell.n, 0, fault, 0)
        sup.begin(inst)
        inst.motion_end, inst.onset = cell.execute(seg, fault)
        redo, end = sup.judge(cell, inst) if judged else (False, inst.motion_end - 1)
        inst.end = end
        cell.commit(end)
        inst.ok, inst.why, inst.dropped = instance_verdict(cell, inst)
        if judged:
            ledgers[inst.knot].apply(inst)
        out.append(inst)
        if redo and attempts[slot] + 1 < cp.max_attempts:
            inst.redo = True
            again = slot
            if sup.redo_from_grasp(inst):
                again = max(s for s in range(slot + 1) if plan[s].label == A.GRASP and knots[s] == inst.knot)
            for s in range(again, slot + 1):
                attempts[s] += 1
            slot = again
        else:
            slot += 1
    tied = sum(1 for led in ledgers if led.tied)
    return EpisodeResult(index, sup.name, out, tied, n_knots, cell.n, time.perf_counter() - t0, cell if keep_cell else None)


# -------------------------------------------------------------------------------- the experiment
@dataclass(frozen=True)
class Config:
    """One supervisor of the comparison: ``kind`` open loop / oracle / classifier (its run key, sensor, filter)."""

    kind: str
    model: str = ""
    sensor: str = ""
    filtered: bool = False
    run_key: str = ""
    threshold: float | None = None

    @property
    def name(self) -> str:
        if self.kind != "classifier":
            return self.kind
        return f"{self.model} {'FSM' if self.filtered else 'raw'} ({self.sensor})"


def configs(params: Params, frame_table: pd.DataFrame) -> list[Config]:
    """Open loop, oracle, and every classifier of ``closed_loop.models`` x ``sensors`` x {raw, FSM}
    (its run from the store: ClosedLoopError naming it if it is missing)."""
    from rugbot import runs

    out = [Config("open loop"), Config("oracle")]
    for sensor in params.closed_loop.sensors:
        for model in params.closed_loop.models:
            spec = runs.make_spec(params, frame_table, model, "mixed", SENSORS[sensor])
            if runs.load(spec) is None:
                raise ClosedLoopError(f"closed loop: run {spec.label()} ({spec.key}) is not in the run store: "
                                      "train it first (grid.run_section(params, frame_table, 'closed_loop'))")
            out += [Config("classifier", model, sensor, f, spec.key) for f in (False, True)]
    return out


def supervisor_of(cfg: Config, params: Params, decoder) -> Supervisor:
    from rugbot import runs

    if cfg.kind == "open loop":
        return OpenLoop()
    if cfg.kind == "oracle":
        return Oracle()
    r = runs.load_key(cfg.run_key)
    if r is None:
        raise ClosedLoopError(f"closed loop: run {cfg.run_key} is not in the run store (or is unreadable)")
    return from_run(r, cfg.sensor, params, decoder if cfg.filtered else None, cfg.threshold)


def _rows(cfg: Config, res: EpisodeResult, split: str) -> list[dict]:
    return [{"supervisor": cfg.name, "split": split, "episode": res.index, "slot": i.slot, "label": NAMES[int(i.label)],
             "knot": i.knot, "attempt": i.attempt, "start": i.start, "motion_end": i.motion_end, "end": i.end,
             "fault": i.fault.kind if i.fault else "", "onset": i.onset, "ok": i.ok, "why": i.why, "redo": i.redo,
             "dropped": i.dropped, "score": i.score, "judged": i.label in JUDGED} for i in res.instances]


def _episodes(args) -> tuple[list[dict], list[dict]]:
    cfg, params, decoder, indices, split = args
    import torch

    torch.set_num_threads(1)
    ctx = context(params)
    sup = supervisor_of(cfg, params, decoder)
    base = EPISODE_BASE + (VAL_BASE if split == "val" else 0)
    inst, eps = [], []
    for i in indices:
        res = run_episode(ctx, i, sup, base=base)
        inst += _rows(cfg, res, split)
        eps.append({"supervisor": cfg.name, "split": split, "episode": i, "knots_tied": res.knots_tied,
                    "knots": res.n_knots, "frames": res.frames, "seconds": res.seconds})
    return inst, eps


def _pool_map(tasks: list, workers: int, progress: bool, desc: str) -> list:
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    if workers <= 1 or len(tasks) <= 1:
        return [_episodes(t) for t in bar(tasks, desc=desc, disable=not progress)]
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=get_context("spawn")) as ex:
        return list(bar(ex.map(_episodes, tasks), total=len(tasks), desc=desc, disable=not progress))


def choose_thresholds(val: pd.DataFrame, candidates) -> pd.DataFrame:
    """Per classifier supervisor, the recognition threshold with the best Youden J (fail-detection
    rate minus false-redo rate) over the judged instances of the validation episodes; ties go to
    the lowest (fewest redos). ``val``: instance rows with ``score`` and ``ok``."""
    out = []
    for name, g in val[val["judged"]].groupby("supervisor", sort=False):
        bad, s = ~g["ok"].to_numpy(bool), g["score"].to_numpy(float)
        best = None
        for t in candidates:
            hit = s < t
            tpr = (hit & bad).sum() / max(bad.sum(), 1)
            fpr = (hit & ~bad).sum() / max((~bad).sum(), 1)
            if best is None or tpr - fpr > best[1] + 1e-12:
                best = (t, tpr - fpr, tpr, fpr)
        out.append({"supervisor": name, "threshold": best[0], "Youden J": best[1], "val recall": best[2],
                    "val false-redo rate": best[3], "val failed": int(bad.sum()), "val instances": len(g)})
    return pd.DataFrame(out)


@dataclass
class Outcome:
    """Notebook 11's results: instance rows, episode rows, the thresholds and the configs."""

    instances: pd.DataFrame
    episodes: pd.DataFrame
    thresholds: pd.DataFrame
    configs: list[Config]
    seconds: dict


def run(params: Params, frame_table: pd.DataFrame, decoder, workers: int = 2, progress: bool = True) -> Outcome:
    """Choose every classifier's threshold on the validation episodes, then score every supervisor
    on the test episodes (the same seeded episodes and faults for all)."""
    cp = params.closed_loop
    cfgs = configs(params, frame_table)
    clf = [c for c in cfgs if c.kind == "classifier"]
    t0 = time.perf_counter()
    val = _pool_map([(c, params, decoder, range(cp.val_episodes), "val") for c in clf], workers, progress,
                    "closed loop: validation")
    val_inst = pd.DataFrame([r for rows, _ in val for r in rows])
    th = choose_thresholds(val_inst, cp.thresholds)
    t1 = time.perf_counter()
    chosen = dict(zip(th["supervisor"], th["threshold"]))
    cfgs = [replace(c, threshold=float(chosen[c.name])) if c.kind == "classifier" else c for c in cfgs]
    # longest first (the Transformer), so no core waits on one long task at the end
    order = sorted(cfgs, key=lambda c: {"transformer": 0, "conv1d": 1, "logreg_window": 2}.get(c.model, 3))
    test = _pool_map([(c, params, decoder, range(cp.test_episodes), "test") for c in order], workers, progress,
                     "closed loop: test")
    inst = pd.DataFrame([r for rows, _ in val + test for r in rows])
    eps = pd.DataFrame([e for _, es in val + test for e in es])
    return Outcome(inst, eps, th, cfgs, {"validation": t1 - t0, "test": time.perf_counter() - t1})


def _boot(values: np.ndarray, stat, n_boot: int, seed: int) -> tuple[float, float]:
    if n_boot <= 0 or len(values) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    b = np.array([stat(values[rng.integers(0, len(values), len(values))]) for _ in range(n_boot)], dtype=float)
    b = b[np.isfinite(b)]                  # a resample with nothing to measure (no redo: no precision)
    if not len(b):
        return float("nan"), float("nan")
    lo, hi = np.percentile(b, [2.5, 97.5])
    return float(lo), float(hi)


def _fmt(v: float, ci: tuple[float, float], digits: int = 2) -> str:
    if not np.isfinite(v):
        return "n/a"
    if not all(np.isfinite(ci)):
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def summary(out: Outcome, params: Params) -> pd.DataFrame:
    """One row per supervisor on the test episodes: knots tied per episode, fault-detection recall and
    precision, latency, false redos per episode and their rate (the share of the instances done right
    that it redid: the recall a supervisor redoing at random would have), and frames per tied knot
    against the oracle's, each
    with a 95% interval over episodes (percentile bootstrap, ``closed_loop.bootstrap``)."""
    cp = params.closed_loop
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"]]
    eps = out.episodes[out.episodes["split"] == "test"]
    th = dict(zip(out.thresholds["supervisor"], out.thresholds["threshold"]))
    per = {}
    for name, g in inst.groupby("supervisor", sort=False):
        e = g.groupby("episode")
        per[name] = pd.DataFrame({
            "tp": e.apply(lambda d: int((~d["ok"] & d["redo"]).sum()), include_groups=False),
            "fp": e.apply(lambda d: int((d["ok"] & d["redo"]).sum()), include_groups=False),
            "fn": e.apply(lambda d: int((~d["ok"] & ~d["redo"]).sum()), include_groups=False),
            "tn": e.apply(lambda d: int((d["ok"] & ~d["redo"]).sum()), include_groups=False),
            "lat": e.apply(lambda d: float((d["end"] - d["onset"])[~d["ok"] & d["redo"]].sum()), include_groups=False),
        })
    oracle = eps[eps["supervisor"] == "oracle"].set_index("episode")
    o_rate = oracle["frames"].sum() / max(oracle["knots_tied"].sum(), 1)
    rows = []
    for k, cfg in enumerate(out.configs):
        ep = eps[eps["supervisor"] == cfg.name].set_index("episode").sort_index()
        d = per[cfg.name].reindex(ep.index).fillna(0)
        arr = np.column_stack([ep["knots_tied"], ep["frames"], d["tp"], d["fp"], d["fn"], d["lat"], d["tn"]]).astype(float)
        seed = params.seed + k
        ratio = lambda a: (a[:, 1].sum() / max(a[:, 0].sum(), 1)) / o_rate   # noqa: E731
        rec = lambda a: a[:, 2].sum() / (a[:, 2].sum() + a[:, 4].sum()) if (a[:, 2].sum() + a[:, 4].sum()) else np.nan  # noqa: E731
        prec = lambda a: a[:, 2].sum() / (a[:, 2].sum() + a[:, 3].sum()) if (a[:, 2].sum() + a[:, 3].sum()) else np.nan  # noqa: E731
        lat = lambda a: a[:, 5].sum() / a[:, 2].sum() if a[:, 2].sum() else np.nan  # noqa: E731
        tied = lambda a: a[:, 0].mean()   # noqa: E731
        fpe = lambda a: a[:, 3].mean()    # noqa: E731
        fpr = lambda a: a[:, 3].sum() / (a[:, 3].sum() + a[:, 6].sum()) if (a[:, 3].sum() + a[:, 6].sum()) else np.nan  # noqa: E731
        val = lambda f: _fmt(f(arr), _boot(arr, f, cp.bootstrap, seed))   # noqa: E731
        rows.append({"Supervisor": cfg.name, "Sensor": cfg.sensor or ("ground truth" if cfg.kind == "oracle" else "none"),
                     "Threshold": "" if cfg.kind != "classifier" else f"{th[cfg.name]:.2f}",
                     "Knots tied / episode": val(tied), "Detection recall": val(rec), "Detection precision": val(prec),
                     "Latency (frames)": _fmt(lat(arr), _boot(arr, lat, cp.bootstrap, seed), 1),
                     "False redos / episode": val(fpe), "False-redo rate": val(fpr),
                     "Time per tied knot vs oracle": val(ratio),
                     "tied": tied(arr), "recall": rec(arr), "precision": prec(arr), "false_redo_rate": fpr(arr),
                     "time_ratio": ratio(arr), "episodes": len(arr)})
    return pd.DataFrame(rows)


NO_FAULT = "no fault (placement)"   # an instance done wrong with no fault injected: the arm's own placement error


def by_fault(out: Outcome) -> pd.DataFrame:
    """Per supervisor and fault kind (and 'none' for instances done wrong with no fault injected), the
    share of the failed test instances it redid."""
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"] & ~out.instances["ok"]]
    inst = inst.assign(fault=inst["fault"].replace("", NO_FAULT))
    t = inst.groupby(["supervisor", "fault"], sort=False)["redo"].agg(["mean", "size"]).reset_index()
    t["detected"] = [f"{m:.2f} ({int(round(m * n))}/{n})" for m, n in zip(t["mean"], t["size"])]
    wide = t.pivot(index="supervisor", columns="fault", values="detected").reindex([c.name for c in out.configs])
    return wide.fillna("").reset_index()


# --------------------------------------------------------------------------- one episode, shown
@dataclass
class Example:
    """One test episode under one supervisor, kept whole for the timeline figure and the video."""

    config: Config
    result: EpisodeResult
    supervisor: Supervisor


def example(out: Outcome, params: Params, decoder, summary_table: pd.DataFrame) -> Example | None:
    """The best classifier supervisor (most knots tied, then recall) on its first test episode
    with a detected fault, run again with everything kept (None: no classifier detected one)."""
    clf = summary_table[summary_table["Supervisor"].isin([c.name for c in out.configs if c.kind == "classifier"])]
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"]]
    for name in clf.sort_values(["tied", "recall"], ascending=False)["Supervisor"]:
        hits = inst[(inst["supervisor"] == name) & ~inst["ok"] & inst["redo"] & (inst["fault"] != "")]
        if len(hits):
            cfg = next(c for c in out.configs if c.name == name)
            sup = supervisor_of(cfg, params, decoder)
            res = run_episode(context(params), int(hits["episode"].iloc[0]), sup, keep_cell=True)
            return Example(cfg, res, sup)
    return None


def commanded(res: EpisodeResult) -> np.ndarray:
    """(frames,) the commanded sub-action of every frame (the held frames belong to their instance)."""
    out = np.zeros(res.frames, np.int64)
    for i in res.instances:
        out[i.start:i.end + 1] = int(i.label)
    return out


def plot_timeline(ex: Example):
    """The episode's timeline: commanded primitive, recognised sub-action, the belief in the commanded
    one, the injected faults and the supervisor's redos."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from rugbot.sequences import runs_of
    from rugbot.taxonomy import ABBREVS, COLOURS

    res, sup = ex.result, ex.supervisor
    cmd = commanded(res)
    n_known = len(sup.cls)
    fig, axes = plt.subplots(3, 1, figsize=(13.5, 5.2), sharex=True, gridspec_kw={"height_ratios": [0.5, 0.5, 1.4]})
    for ax, lab, title in ((axes[0], cmd, "commanded"), (axes[1], sup.cls, "recognised")):
        for a, b, c in zip(*runs_of(lab)):
            ax.axvspan(a - 0.5, b - 0.5, color=COLOURS[c], lw=0)
            if b - a > 14:
                ax.text((a + b) / 2, 0.5, ABBREVS[c], ha="center", va="center", fontsize=7, color="white")
        ax.set_yticks([])
        ax.set_ylabel(title, rotation=0, ha="right", va="center", fontsize=9)
    belief = sup.belief[np.arange(n_known), cmd[:n_known]]
    axes[2].plot(np.arange(n_known), belief, lw=0.9, color="0.2",
                 label=("FSM filter's" if sup.filtered else "model's") + " belief in the commanded sub-action")
    for i in res.instances:
        if i.fault is not None:
            for ax in axes:
                ax.axvline(i.onset, color="red", lw=1.2, ls="--")
            axes[2].text(i.onset, 1.02, i.fault.kind.replace("_", " "), color="red", fontsize=7, ha="left", va="bottom")
        if i.redo:
            for ax in axes:
                ax.axvline(i.end, color="black", lw=1.2)
            axes[2].text(i.end, -0.08, "redo", fontsize=7, ha="center", va="top")
    axes[2].set_ylim(-0.15, 1.12)
    axes[2].set_ylabel("belief", fontsize=9)
    axes[2].set_xlabel("frame (20 fps)")
    axes[2].set_xlim(-0.5, res.frames - 0.5)
    axes[2].legend(loc="lower left", fontsize=7, frameon=False)
    handles = [Patch(color=COLOURS[i], label=NAMES[i]) for i in range(len(NAMES))]
    handles += [plt.Line2D([], [], color="red", ls="--", label="fault injected"),
                plt.Line2D([], [], color="black", label="detected: redo")]
    fig.legend(handles=handles, loc="upper center", ncol=9, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 1.02))
    fig.suptitle(f"Closed loop, test episode {res.index}: {ex.config.name} supervising; "
                 f"{res.knots_tied} of {res.n_knots} knots tied", y=1.08, fontsize=11)
    fig.tight_layout()
    return fig


def write_video(ex: Example, path, params: Params, n_frames: int | None = None, width: int | None = None,
                progress: bool = True) -> Path | None:
    """A rendered mp4 (20 fps, mp4v, written atomically) of ``n_frames`` frames of the example episode from
    a little before its first detected fault: the arm from the wide camera, the commanded and the recognised
    sub-action drawn on each frame, and the fault and redo when they happen. The yarn is not drawn."""
    import cv2

    from rugbot.cache import atomic_path
    from rugbot.sim.render import Renderer
    from rugbot.taxonomy import COLOURS_BGR

    cp = params.closed_loop
    n_frames = cp.video_frames if n_frames is None else n_frames
    width = cp.video_width if width is None else width
    if n_frames <= 0:
        return None
    res, sup, cell = ex.result, ex.supervisor, ex.result.cell
    cmd = commanded(res)
    first = min((i.onset for i in res.instances if i.redo and i.fault is not None), default=0)
    a = max(0, min(first - n_frames // 4, res.frames - n_frames))
    b = min(res.frames, a + n_frames)
    h = int(round(width * 3 / 4)) // 2 * 2
    ep = E.Episode(res.index, 0, pd.DataFrame(), cell.qpos, cell.tip, cell.jaw, cell.segments, cell.start_pair)
    marks = {}
    for i in res.instances:
        if i.fault is not None:
            for f in range(i.onset, min(i.onset + 20, res.frames)):
                marks[f] = (f"fault: {i.fault.kind.replace('_', ' ')}", (0, 0, 230))
        if i.redo:
            for f in range(i.end, min(i.end + 20, res.frames)):
                marks[f] = ("detected: redo", (0, 0, 0))
    path = Path(path)
    rend = Renderer(cell.ctx, width, h)
    try:
        with atomic_path(path) as tmp:
            name = str(tmp) + ".mp4"
            writer = cv2.VideoWriter(name, cv2.VideoWriter_fourcc(*"mp4v"), float(params.sim.fps), (width, h))
            if not writer.isOpened():
                raise ClosedLoopError(f"{path}: cv2.VideoWriter could not open an mp4v writer")
            z = width / 480                              # text scaled with the frame
            put = lambda img, text, org, colour, size=0.45: cv2.putText(   # noqa: E731
                img, text, (int(org[0] * z), int(org[1] * z)), cv2.FONT_HERSHEY_SIMPLEX, size * z, colour,
                max(1, int(round(z))), cv2.LINE_AA)
            try:
                for f in bar(range(a, b), desc=f"render {path.name}", unit="frame", disable=not progress):
                    img = cv2.cvtColor(rend.frame(ep, f, "wide", yarn_on=False), cv2.COLOR_RGB2BGR)
                    c = int(cmd[f])
                    put(img, f"commanded {NAMES[c]}", (8, 20), COLOURS_BGR[c])
                    if f < len(sup.cls):
                        put(img, f"recognised {NAMES[int(sup.cls[f])]}", (8, 40), COLOURS_BGR[int(sup.cls[f])])
                    if f in marks:
                        put(img, marks[f][0], (8, 350), marks[f][1], 0.55)
                    put(img, f"frame {f}", (390, 20), (40, 40, 40), 0.4)
                    writer.write(img)
            finally:
                writer.release()
            Path(name).replace(tmp)
    finally:
        rend.close()
    return path


def describe(table: pd.DataFrame, faults: pd.DataFrame) -> str:
    """The plain-words paragraph that closes notebook 11, read from its tables (``summary``, ``by_fault``)."""
    t = table.set_index("Supervisor")
    o, ora = t.loc["open loop"], t.loc["oracle"]
    clf = t[~t.index.isin(["open loop", "oracle"])]
    best = clf.sort_values(["tied", "recall"], ascending=False).iloc[0]
    pct = lambda v: f"{v:.0%}" if np.isfinite(v) else "n/a"   # noqa: E731
    parts = [f"Over {t['episodes'].iloc[0]} test episodes, open loop ties "
             f"{o['tied']:.2f} knots an episode and the oracle {ora['tied']:.2f}. The classifier supervisor that ties the "
             f"most, {best.name}, ties {best['tied']:.2f}: it redoes {pct(best['recall'])} of the instances done wrong and "
             f"{pct(best['false_redo_rate'])} of those done right, and takes {best['time_ratio']:.1f}x the oracle's "
             "time per tied knot."]
    if np.isfinite(best["false_redo_rate"]) and best["recall"] - best["false_redo_rate"] < 0.1:
        parts.append("Redoing at random at that rate would catch as many: its redos tie more knots only by doing "
                     "more attempts.")
    worse = clf[clf["tied"] < o["tied"] - 1e-9]
    parts.append(f"{len(worse)} of the {len(clf)} classifier supervisors tie fewer knots than open loop"
                 + (f" ({', '.join(worse.index)})." if len(worse) else "."))
    f = faults.set_index("supervisor")
    for sensor in ("robot", "observer"):
        rows = clf[clf["Sensor"] == sensor]
        if rows.empty:
            continue
        name = rows.sort_values(["tied", "recall"], ascending=False).index[0]
        kinds = [k for k in FAULT_KINDS if k in f.columns and str(f.loc[name, k])]
        if kinds:
            parts.append(f"With the {sensor}'s features ({name}), the failed instances redone by fault kind: " +
                         "; ".join(f"{k.replace('_', ' ')} {f.loc[name, k]}" for k in kinds) +
                         f", against {pct(t.loc[name, 'false_redo_rate'])} of the instances done right.")
    return " ".join(parts)
