"""The closed loop's robot and its ground truth: the SO-101 executed one commanded instance at a time
(:class:`Cell`), the injected faults, and whether each instance and knot was done right
(:func:`instance_verdict`, :class:`KnotLedger`). See :mod:`rugbot.closed_loop`."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import mujoco
import mujoco.rollout
import numpy as np

from rugbot.errors import RugbotError
from rugbot.params import Params
from rugbot.sim import episode as E
from rugbot.sim.primitives import GRIP_CLOSED, GRIP_OPEN
from rugbot.taxonomy import SubAction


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


