"""One scripted episode: the FSM ties a run of knots, the SO-101 executes it under physics.

An episode is fully determined by ``(params.seed, index, attempt)``:

1. **Plan.** The FSM sequence of :func:`rugbot.taxonomy.row_sequence` for
   ``sim.knots_per_episode`` knots on consecutive pairs, from a start pair drawn as the
   choreography says (:func:`rugbot.knot.start_pair`); the episode starts and ends at the rest. Each
   primitive instance gets a duration (``sim.durations_s`` times a uniform factor
   1 +/- ``sim.duration_jitter``) rounded to whole frames, and a joint offset drawn from
   N(0, ``sim.joint_noise_rad``^2) on each of the five arm joints, added to every IK waypoint of
   that instance (the shape of a loop is kept, its placement and arm posture vary).
2. **Interpolate.** Per primitive, a clamped cubic spline in joint space from the current
   posture through its waypoints (zero velocity at both ends, C2 inside); the gripper follows a
   monotone (PCHIP) curve through its targets. Sampled at every physics step.
3. **Simulate.** The splines are the position actuators' set-points; ``mujoco.rollout`` steps
   the arm under physics (``mj_step``, ``sim.timestep``) and records the hook sites.
4. **Record** at ``sim.fps``: the 13 features (:func:`features`), plus feature noise, labelled by
   the FSM state that produced the frame.
5. **Validate** (:func:`validate`): loops must engage a thread, PULL must keep the gripper
   closed, no non-finite value, no joint-limit hit, no jump. A rejected episode is replaced by
   the caller with the next attempt's seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline, PchipInterpolator

from rugbot.features import FEATURE_NAMES, group_columns
from rugbot.knot import Knot, knot_of, start_pair
from rugbot.params import Params
from rugbot.sequences import runs_of
from rugbot.sim import scene as scene_mod
from rugbot.sim.ik import IKError
from rugbot.sim.primitives import GRIP_CLOSED, Library
from rugbot.taxonomy import SubAction, row_sequence

DURATION_KEYS = {a: a.name.lower() for a in SubAction}


class EpisodeRejected(Exception):
    """An episode that failed validation; ``category`` is a short key, ``str()`` the reason."""

    def __init__(self, category: str, reason: str):
        super().__init__(reason)
        self.category = category


@dataclass
class Context:
    """Everything an episode needs that does not change between episodes (one per process)."""

    params: Params
    knot: Knot | None = None   # the choreography the robot executes (None: rugbot.knot.knot_of(params))

    def __post_init__(self):
        s = self.params.sim
        self.knot = self.knot or knot_of(self.params)
        self.scene = scene_mod.build(self.params)
        self.data = mujoco.MjData(self.scene.model)
        self.steps_per_frame = int(round(1.0 / (s.fps * s.timestep)))
        self._lib = None

    @property
    def lib(self) -> Library:       # built lazily: a rest pose the arm cannot reach is an episode error
        if self._lib is None:
            self._lib = Library(self.scene, self.knot)
        return self._lib


@dataclass
class Segment:
    label: SubAction
    pair: int
    frames: int
    offset: np.ndarray      # (5,) joint noise of this instance
    shift_m: float = 0.0    # the whole primitive placed this far along the row (u), outward for a loop
                            # (a closed-loop fault, rugbot.closed_loop; 0 in every scripted episode)


@dataclass
class Episode:
    """A simulated episode: its frame table and, for rendering, the recorded postures."""

    index: int
    attempt: int
    table: pd.DataFrame           # frame, label, 13 features
    qpos: np.ndarray              # (frames, nq) recorded postures (for replay / rendering)
    tip: np.ndarray               # (frames, 3) hook tip, world
    jaw: np.ndarray               # (frames, 3) gripper jaw tips, world
    segments: list[Segment]
    start_pair: int

    @property
    def labels(self) -> np.ndarray:
        return self.table["label"].to_numpy()

    def segment_of_frame(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.segments)), [s.frames for s in self.segments])


def rng_for(seed: int, index: int, attempt: int) -> np.random.Generator:
    """The episode's own random stream: independent of worker count and of other episodes."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(attempt)]))


def plan(params: Params, rng: np.random.Generator, index: int = 0) -> tuple[int, list[Segment]]:
    """The FSM timeline of episode ``index``: start pair and the primitive instances."""
    s, n_pairs = params.sim, params.warp.n_pairs
    k = s.knots_per_episode
    if k > n_pairs:
        raise ValueError(f"sim.knots_per_episode ({k}) exceeds warp.n_pairs ({n_pairs}): one row has only {n_pairs} knots")
    start = start_pair(index, n_pairs, k, params.assumptions.start_pair)
    segs, pair = [], start
    for label in row_sequence(k):
        base = getattr(s.durations_s, DURATION_KEYS[label])
        dur = base * rng.uniform(1 - s.duration_jitter, 1 + s.duration_jitter)
        frames = max(2, int(round(dur * s.fps)))
        segs.append(Segment(label, pair, frames, rng.normal(0.0, s.joint_noise_rad, 5)))
        if label == SubAction.ADVANCE:
            pair += 1
    return start, segs


def segment_controls(ctx: Context, seg: Segment, q: np.ndarray, g: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One primitive instance's set-points (seg.frames x steps per frame, 6) from set-point (q, g),
    and the set-point it ends at (its last waypoint: the next instance starts there)."""
    spf, dt = ctx.steps_per_frame, ctx.params.sim.timestep
    jp = ctx.lib.plan(seg.label, seg.pair, seg.shift_m)
    n = seg.frames * spf
    T = n * dt
    times = np.concatenate([[0.0], jp.phase * T])
    Q = np.vstack([q, jp.q + seg.offset])
    G = np.concatenate([[g], jp.gripper])
    t = (np.arange(n) + 1) * dt
    arm = CubicSpline(times, Q, axis=0, bc_type="clamped")(t)
    grip = PchipInterpolator(times, G)(t)
    return np.column_stack([arm, grip]), Q[-1], float(G[-1])


def controls(ctx: Context, segs: list[Segment], q0: np.ndarray, g0: float) -> np.ndarray:
    """Position set-points (steps, 6) for the whole episode, one row per physics step."""
    out, q, g = [], q0, g0
    for seg in segs:
        rows, q, g = segment_controls(ctx, seg, q, g)
        out.append(rows)
    return np.vstack(out)


def simulate(ctx: Context, index: int, attempt: int = 0) -> Episode:
    """Plan, simulate and record one episode (no validation; see :func:`validate`)."""
    p, sc = ctx.params, ctx.scene
    rng = rng_for(p.seed, index, attempt)
    start, segs = plan(p, rng, index)
    q0 = ctx.lib.rest + rng.normal(0.0, p.sim.joint_noise_rad, 5)
    ctrl = controls(ctx, segs, q0, GRIP_CLOSED)
    ctrl = np.clip(ctrl, sc.model.actuator_ctrlrange[:, 0], sc.model.actuator_ctrlrange[:, 1])

    m, d = sc.model, ctx.data
    mujoco.mj_resetData(m, d)
    d.qpos[sc.qadr] = np.concatenate([q0, [GRIP_CLOSED]])
    d.ctrl[:] = ctrl[0]
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    state, sens = mujoco.rollout.rollout(m, d, state0, ctrl[None])
    spf = ctx.steps_per_frame
    rows = np.arange(spf - 1, ctrl.shape[0], spf)          # the state at the end of each frame interval
    qpos = state[0, rows, 1:1 + m.nq]
    sens = sens[0, rows]
    tip, base, jaw = sens[:, 0:3], sens[:, 3:6], sens[:, 6:9]
    labels = np.repeat([int(s.label) for s in segs], [s.frames for s in segs])
    feats = features(sc, tip, base, qpos, rng, p.sim.feature_noise)
    table = pd.DataFrame(feats, columns=list(FEATURE_NAMES))
    table.insert(0, "label", labels.astype(np.int64))
    table.insert(0, "frame", np.arange(len(labels), dtype=np.int64))
    return Episode(index, attempt, table, qpos, tip, jaw, segs, start)


def features(sc: scene_mod.Scene, tip: np.ndarray, base: np.ndarray, qpos: np.ndarray,
             rng: np.random.Generator | None = None, noise: float = 0.0) -> np.ndarray:
    """The 13-feature contract from recorded hook sites and postures, (frames, 13) float32.

    Position: the tip projected through the overhead camera, normalised to the warp-frame box
    in that image. Feature noise N(0, noise^2) is added to every continuous channel at
    recording; velocity is then the per-frame difference of the *recorded* positions (the
    tracker's definition; 0 at frame 0) and engagement is :meth:`rugbot.warp.Warp.engaged` of
    the recorded position -- the same rule on the same kind of signal as the tracker, so the
    0/1 channel gets no noise of its own. Orientation is the unit image direction (pixels, x
    right, y down) from the shaft's upper end to its tip, renormalised after noise. Gripper is
    the joint's position scaled to 0 (closed) .. 1 (open) over its range, clipped to [0, 1].
    """
    n = len(tip)
    if rng is not None and noise > 0:   # drawn in this order: position, orientation, gripper, joints
        eps = np.column_stack([rng.normal(0.0, noise, (n, 2)), rng.normal(0.0, noise, (n, 2)),
                               rng.normal(0.0, noise, n), rng.normal(0.0, noise, (n, 5))])
    else:
        eps = np.zeros((n, NOISE_COLUMNS))
    return features_with_noise(sc, tip, base, qpos, eps)


NOISE_COLUMNS = 10   # feature noise per frame: position 2, orientation 2, gripper 1, joints 5


def features_with_noise(sc: scene_mod.Scene, tip: np.ndarray, base: np.ndarray, qpos: np.ndarray,
                        eps: np.ndarray) -> np.ndarray:
    """:func:`features` with the recording noise given, one row of :data:`NOISE_COLUMNS` a frame (so a
    closed-loop episode, recorded an instance at a time, draws each frame's noise once)."""
    pos = sc.normalise(tip) + eps[:, 0:2]
    vel = np.vstack([np.zeros((1, 2)), np.diff(pos, axis=0)])
    dvec = sc.camera.project(tip) - sc.camera.project(base)
    dvec = dvec / np.linalg.norm(dvec, axis=1, keepdims=True) + eps[:, 2:4]
    dvec = dvec / np.linalg.norm(dvec, axis=1, keepdims=True)
    eng = sc.warp.engaged(pos[:, 0], pos[:, 1])
    q = qpos[:, sc.qadr]
    lo, hi = sc.joint_range[5]
    grip = np.clip((q[:, 5] - lo) / (hi - lo) + eps[:, 4], 0.0, 1.0)
    joints = q[:, :5] + eps[:, 5:10]
    return np.column_stack([pos, vel, dvec, eng, grip, joints]).astype(np.float32)


def validate(table: pd.DataFrame, joint_range: np.ndarray, params: Params) -> None:
    """Raise :class:`EpisodeRejected` naming the first problem of an episode's frame table.

    The paper's automatic checks (§3.3): every LOOP_R / LOOP_L segment has ``hook_engaged``
    active on at least one frame; every PULL keeps the gripper closed (``gripper_open`` below
    ``sim.gripper_closed_below`` on every frame); outliers: no non-finite feature, no arm joint
    within ``sim.joint_limit_margin_rad`` of its limit, no hook jump over ``sim.max_jump``
    (normalised units per frame).
    """
    s = params.sim
    x = table[list(FEATURE_NAMES)].to_numpy(dtype=np.float64)
    lab = table["label"].to_numpy()
    bad = ~np.isfinite(x)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise EpisodeRejected("non_finite", f"non-finite {FEATURE_NAMES[c]} at frame {r}")
    col = {n: i for i, n in enumerate(FEATURE_NAMES)}
    starts, ends, labels = runs_of(lab)
    for label, a, b in zip(map(int, labels), map(int, starts), map(int, ends - 1)):   # b: the segment's last frame
        name = SubAction(label).name
        if label in (SubAction.LOOP_R, SubAction.LOOP_L) and x[a:b + 1, col["hook_engaged"]].max() < 0.5:
            raise EpisodeRejected("loop_not_engaged", f"{name} at frames {a}-{b} never engages a warp thread")
        if label == SubAction.PULL:
            g = x[a:b + 1, col["gripper_open"]]
            if g.max() >= s.gripper_closed_below:
                f = a + int(np.argmax(g))
                raise EpisodeRejected("gripper_open_in_pull", f"gripper open in PULL at frame {f} "
                                      f"(gripper_open {g.max():.2f} >= {s.gripper_closed_below})")
    jc = group_columns("arm_joints")
    q = x[:, jc]
    lo, hi = joint_range[:5, 0], joint_range[:5, 1]
    hit = (q < lo + s.joint_limit_margin_rad) | (q > hi - s.joint_limit_margin_rad)
    if hit.any():
        r, c = np.argwhere(hit)[0]
        raise EpisodeRejected("joint_limit", f"joint-limit hit: {FEATURE_NAMES[jc[c]]} = {q[r, c]:+.3f} rad at frame {r} "
                              f"(range {lo[c]:+.3f} .. {hi[c]:+.3f})")
    step = np.abs(np.diff(x[:, [col["hook_x"], col["hook_y"]]], axis=0)).max(axis=1)
    if len(step) and step.max() > s.max_jump:
        f = int(np.argmax(step)) + 1
        raise EpisodeRejected("jump", f"hook jumps {step.max():.3f} (normalised) at frame {f} (limit {s.max_jump})")


def run(ctx: Context, index: int, attempt: int) -> Episode:
    """Simulate and validate; raise :class:`EpisodeRejected` with the reason if it fails."""
    try:
        ep = simulate(ctx, index, attempt)
    except IKError as e:
        raise EpisodeRejected("ik_unreachable", str(e)) from None
    validate(ep.table, ctx.scene.joint_range, ctx.params)
    return ep
