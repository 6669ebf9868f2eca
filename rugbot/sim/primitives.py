"""Motion primitives: the robot's execution of the choreography in :mod:`rugbot.knot`.

Where the hook tip goes in each sub-action -- every point, relative to the active warp pair,
and the phase at which it is reached -- is the task, and it lives in :mod:`rugbot.knot` only.
This module adds what is the robot's own: straight-line (Cartesian) moves between the points,
with IK points added every 15 mm on the line; the gripper (it holds the yarn from GRASP to PULL and
lets go for BEAT), the shaft tilt (the arm leans the hook away from its base) and the wrist
roll that turns the barb as it passes under a thread. :class:`Library` solves every point by
inverse kinematics once per warp pair and caches the joint-space result; an episode then only
adds its joint noise and interpolates (:mod:`rugbot.sim.episode`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rugbot.knot import KNOT, Knot, Via
from rugbot.params import WarpParams
from rugbot.sim.ik import IK, Target
from rugbot.sim.scene import Scene
from rugbot.taxonomy import SubAction

# Gripper joint targets (rad; the joint's range is -0.17 .. 1.75).
GRIP_OPEN = 1.20
GRIP_CLOSED = 0.0
TILT = 35.0              # default shaft tilt from vertical (deg): leaning away from the robot
BEAT_TILT = 42.0         # the hook is laid flatter to stroke the knot like a comb
LOOP_ROLL = 0.8          # wrist roll as the barb passes under the thread (rad)
# Roll through a loop's seven points: turned fully as the barb passes under the thread.
_LOOP_ROLL_PROFILE = (0.0, 0.35, 0.7, 1.0, 0.7, 0.35, 0.0)
CARTESIAN_STEP_M = 0.015  # between two of the knot's points more than this apart, IK points are added on the line


@dataclass(frozen=True)
class Waypoint:
    """A choreography point with the robot's own gripper, tilt and roll there."""

    via: Via
    gripper: float
    tilt: float = TILT
    roll: float = 0.0

    @property
    def phase(self) -> float:
        return self.via.phase


def waypoints(label: SubAction, warp: WarpParams, knot: Knot = KNOT) -> list[Waypoint]:
    """The robot's waypoints of one primitive: the knot's points plus gripper, tilt and roll."""
    a = SubAction(label)
    vias = knot.vias(a, warp)
    o, c = GRIP_OPEN, GRIP_CLOSED
    if a == SubAction.GRASP:       # open until the knot's "catch yarn" point, then closed on the yarn
        caught = next((i for i, v in enumerate(vias) if v.event == "catch yarn"), len(vias) - 1)
        return [Waypoint(v, o if i < caught else c) for i, v in enumerate(vias)]
    if a in (SubAction.LOOP_R, SubAction.LOOP_L):
        side = 1 if a == SubAction.LOOP_R else -1
        prof = _LOOP_ROLL_PROFILE if len(vias) == len(_LOOP_ROLL_PROFILE) else (0.0,) * len(vias)
        return [Waypoint(v, c, roll=side * LOOP_ROLL * r) for v, r in zip(vias, prof)]
    if a == SubAction.PULL:        # gripper closed on both tails
        return [Waypoint(v, c) for v in vias]
    if a == SubAction.BEAT:        # released; strokes with the hook laid flatter, then straightened
        return [Waypoint(v, o, tilt=BEAT_TILT if i < len(vias) - 1 else TILT) for i, v in enumerate(vias)]
    if a == SubAction.ADVANCE:
        return [Waypoint(v, o) for v in vias]
    if a == SubAction.RESET:       # the gripper closes again to hold the hook's clamp steady at rest
        return [Waypoint(v, c) for v in vias]
    raise ValueError(f"no primitive for {label!r}")


@dataclass(frozen=True)
class JointPlan:
    """A primitive resolved in joint space: phases (n,), arm joints (n, 5), gripper (n,)."""

    phase: np.ndarray
    q: np.ndarray
    gripper: np.ndarray


class Library:
    """IK-resolved primitives for one scene, cached per (sub-action, pair)."""

    def __init__(self, scene: Scene, knot: Knot = KNOT):
        self.scene, self.knot = scene, knot
        knot.check(scene.warp.p)
        self.ik = IK(scene)
        self.q_seed = np.array([0.0, -0.8, 0.6, 1.2, 0.0])
        rest = knot.rest(scene.warp.p)
        self.rest = self.ik.solve(Target(tuple(knot.world(rest, scene.warp.p, 0, scene.warp_z)), TILT, 0.0,
                                         f"RESET point '{rest.name}' (the rest pose)"), self._pair_seed(scene.warp.p.n_pairs - 1))

    def target(self, wp: Waypoint, pair: int, label: str, shift_u: float = 0.0) -> Target:
        p = self.knot.world(wp.via, self.scene.warp.p, pair, self.scene.warp_z)
        p[0] += shift_u
        return Target(tuple(float(x) for x in p), wp.tilt, wp.roll, label)

    @lru_cache(maxsize=None)
    def plan(self, label: SubAction, pair: int, shift_u: float = 0.0) -> JointPlan:
        """Joint-space waypoints of ``label`` at ``pair`` (IKError, naming the point, if any is unreachable);
        ``shift_u`` moves every point that far along the row (metres; a closed-loop fault, else 0)."""
        a = SubAction(label)
        wps = waypoints(a, self.scene.warp.p, self.knot)
        q = self._pair_seed(pair)
        qs, phases, grip = [], [], []
        prev = None
        for i, wp in enumerate(wps):
            name = f"{a.name} point {i} '{wp.via.name}' at pair {pair}"
            tgt = self.target(wp, pair, name, shift_u)
            if prev is not None:   # straight lines between the knot's points (a Cartesian move), not joint-space arcs
                (p0, t0, w0), p1 = prev, np.array(tgt.tip)
                n = int(np.ceil(np.linalg.norm(p1 - p0) / CARTESIAN_STEP_M))
                for f in np.arange(1, n) / max(n, 1):
                    mid = Target(tuple(p0 + f * (p1 - p0)), t0.tilt_deg + f * (tgt.tilt_deg - t0.tilt_deg),
                                 t0.roll + f * (tgt.roll - t0.roll), f"{name} (on the way from point {i - 1})")
                    q = self.ik.solve(mid, q)
                    qs.append(q)
                    phases.append(w0.phase + f * (wp.phase - w0.phase))
                    grip.append(w0.gripper)
            q = self.ik.solve(tgt, q)
            qs.append(q)
            phases.append(wp.phase)
            grip.append(wp.gripper)
            prev = (np.array(tgt.tip), tgt, wp)
        return JointPlan(np.array(phases), np.array(qs), np.array(grip))

    def check_reach(self) -> None:
        """Solve every primitive at every pair it can be used at: IKError names the first unreachable point."""
        n = self.scene.warp.p.n_pairs
        for a in SubAction:
            for pair in range(n - 1 if a == SubAction.ADVANCE else n):
                self.plan(a, pair)

    @lru_cache(maxsize=None)
    def _pair_seed(self, pair: int) -> np.ndarray:
        """The arm hovering over the pair: every primitive at that pair starts its IK from here."""
        wp = Waypoint(Via("hover", 1.0, 0.0, 0.01, 0.03, 0.01, "IK seed"), GRIP_OPEN)
        return self.ik.solve(self.target(wp, pair, f"hover at pair {pair}"), self.q_seed)
