"""Motion primitives: one per sub-action, as task-space waypoints relative to the active warp pair.

Each primitive is a short list of :class:`Waypoint` s -- a hook-tip position given in the pair's
frame (``u`` along the knot row to the right, ``v`` up the image / away from the weaver, ``w``
up from the warp plane, metres, origin at the pair centre on the knot row), the shaft tilt, the
wrist roll, the gripper and the phase (fraction of the primitive's duration) at which it is
reached. :class:`Library` solves every waypoint by inverse kinematics once per warp pair and
caches the joint-space result; an episode then only adds its joint noise and interpolates.

The shapes follow the knot (paper §3.1; Eiland & Eiland 2003): the hook tip goes over a thread,
down the outside, under it and back up between the two threads of the pair (LOOP_R around the
right thread, LOOP_L mirrored around the left), turning the barb with the wrist roll as it
passes under; PULL draws both tails toward the weaver between the threads with the gripper
closed on them; BEAT strokes the knot twice against the previous row with the gripper open;
ADVANCE hops to the next pair; RESET lifts and returns to the rest pose.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rugbot.sim.ik import IK, IKError, Target
from rugbot.sim.scene import Scene
from rugbot.taxonomy import SubAction

# Gripper joint targets (rad; the joint's range is -0.17 .. 1.75).
GRIP_OPEN = 1.20
GRIP_CLOSED = 0.0
TILT = 35.0              # default shaft tilt from vertical (deg): leaning away from the robot
LOOP_R_M = 0.0075        # radius of the hook tip's loop around a thread (m): clears a 2 mm yarn around a 2 mm thread
LOOP_ROLL = 0.8          # wrist roll as the barb passes under the thread (rad)
REST_TIP = (-0.10, -0.075, 0.11)   # rest: hook raised over the near-left corner of the frame (world, m)


@dataclass(frozen=True)
class Waypoint:
    phase: float          # 0 < phase <= 1 of the primitive's duration
    u: float
    v: float
    w: float
    gripper: float
    tilt: float = TILT
    roll: float = 0.0
    next_pair: bool = False   # ADVANCE: position relative to the next pair
    world: tuple[float, float, float] | None = None   # absolute target (RESET's rest)


def _loop(side: int, g2: float) -> list[Waypoint]:
    """Loop around the thread at u = side * g2 (side +1 right, -1 left)."""
    r, v, c = LOOP_R_M, 0.006, GRIP_CLOSED
    xt = side * g2
    roll = side * LOOP_ROLL
    return [
        Waypoint(0.12, 0.0, 0.008, 0.014, c),
        Waypoint(0.28, xt, v, r, c, roll=0.35 * roll),            # over the thread
        Waypoint(0.42, xt + side * r, v, 0.0, c, roll=0.7 * roll),  # down its outside
        Waypoint(0.56, xt, v, -r, c, roll=roll),                  # under it (barb turned)
        Waypoint(0.70, xt - side * r, v, 0.0, c, roll=0.7 * roll),  # up between the threads
        Waypoint(0.84, xt, v, r, c, roll=0.35 * roll),            # over again: the wrap is closed
        Waypoint(1.00, 0.0, 0.004, 0.016, c),
    ]


def waypoints(label: SubAction, thread_gap_m: float) -> list[Waypoint]:
    """The task-space waypoints of one primitive."""
    g2, o, c = thread_gap_m / 2, GRIP_OPEN, GRIP_CLOSED
    if label == SubAction.GRASP:      # take the yarn presented at the feeder just beyond the knot row
        return [Waypoint(0.40, 0.0, 0.032, 0.040, o), Waypoint(0.65, 0.0, 0.032, 0.012, o),
                Waypoint(0.85, 0.0, 0.032, 0.012, c), Waypoint(1.00, 0.0, 0.024, 0.022, c)]
    if label == SubAction.LOOP_R:
        return _loop(+1, g2)
    if label == SubAction.LOOP_L:
        return _loop(-1, g2)
    if label == SubAction.PULL:       # both tails toward the weaver, gripper closed on them
        return [Waypoint(0.25, 0.0, 0.000, 0.008, c), Waypoint(0.65, 0.0, -0.022, 0.014, c),
                Waypoint(1.00, 0.0, -0.040, 0.022, c)]
    if label == SubAction.BEAT:       # release, then two comb strokes against the previous row
        t = 42.0
        return [Waypoint(0.20, 0.0, 0.010, 0.020, o, tilt=t), Waypoint(0.40, 0.0, -0.010, 0.003, o, tilt=t),
                Waypoint(0.60, 0.0, 0.008, 0.018, o, tilt=t), Waypoint(0.80, 0.0, -0.010, 0.003, o, tilt=t),
                Waypoint(1.00, 0.0, 0.004, 0.030, o)]
    if label == SubAction.ADVANCE:    # lift and hop to the next pair's feeder
        return [Waypoint(0.35, 0.0, 0.010, 0.045, o), Waypoint(1.00, 0.0, 0.028, 0.045, o, next_pair=True)]
    if label == SubAction.RESET:      # lift and go back to rest
        return [Waypoint(0.30, 0.0, 0.010, 0.060, c), Waypoint(1.00, 0, 0, 0, c, tilt=TILT, world=REST_TIP)]
    raise ValueError(f"no primitive for {label!r}")


@dataclass(frozen=True)
class JointPlan:
    """A primitive resolved in joint space: phases (n,), arm joints (n, 5), gripper (n,)."""

    phase: np.ndarray
    q: np.ndarray
    gripper: np.ndarray


class Library:
    """IK-resolved primitives for one scene, cached per (sub-action, pair)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.ik = IK(scene)
        self.q_seed = np.array([0.0, -0.8, 0.6, 1.2, 0.0])
        self.rest = self.ik.solve(Target(REST_TIP, TILT, 0.0, "rest pose"), np.array([-0.9, -0.4, 0.2, 1.2, 0.0]))

    def target(self, wp: Waypoint, pair: int, label: str) -> Target:
        if wp.world is not None:
            return Target(wp.world, wp.tilt, wp.roll, label)
        w = self.scene.warp
        n = pair + 1 if wp.next_pair else pair
        if not 0 <= n < w.p.n_pairs:
            raise IKError(f"IK target {label}: pair {n} does not exist (warp has {w.p.n_pairs} pairs)")
        c = float(w.pair_centres_m[n])
        return Target((c + wp.u, w.knot_row_y_m + wp.v, self.scene.warp_z + wp.w), wp.tilt, wp.roll, label)

    @lru_cache(maxsize=None)
    def plan(self, label: SubAction, pair: int) -> JointPlan:
        """Joint-space waypoints of ``label`` at ``pair`` (IKError if any is unreachable)."""
        wps = waypoints(SubAction(label), self.scene.warp.p.thread_gap_m)
        q = self._pair_seed(pair)
        qs = []
        for i, wp in enumerate(wps):
            q = self.ik.solve(self.target(wp, pair, f"{SubAction(label).name}[{i}] at pair {pair}"), q)
            qs.append(q)
        return JointPlan(np.array([w.phase for w in wps]), np.array(qs), np.array([w.gripper for w in wps]))

    @lru_cache(maxsize=None)
    def _pair_seed(self, pair: int) -> np.ndarray:
        """The arm hovering over the pair: every primitive at that pair starts its IK from here."""
        wp = Waypoint(1.0, 0.0, 0.01, 0.03, GRIP_OPEN)
        return self.ik.solve(self.target(wp, pair, f"hover at pair {pair}"), self.q_seed)
