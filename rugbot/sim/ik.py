"""Inverse kinematics of the SO-101 hook: damped least squares on a 5-row task.

A task-space target is the hook tip position (3 rows), the shaft's tilt from vertical (1 row:
the z component of the unit base->tip direction) and the wrist-roll angle (1 row, a joint
target that turns the hook's barb). Five rows on five arm joints: the solution is unique near
the previous one, so waypoints are solved in sequence, each warm-started from the last.

IK runs once per waypoint (never inside the physics loop). A target it cannot reach within
tolerance raises :class:`IKError`, which names the target and the residual: an episode that
needs it is rejected with that reason, never silently filled with a wrong pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rugbot.sim.scene import Scene

POS_TOL_M = 0.0015     # tip position residual accepted (m)
TILT_TOL = 0.03        # residual on the shaft direction's z component
ROLL_TOL = 0.02        # rad


class IKError(ValueError):
    """An unreachable task-space target; ``str()`` names it and says by how much it was missed."""


@dataclass(frozen=True)
class Target:
    """One task-space waypoint of the hook (world frame)."""

    tip: tuple[float, float, float]
    tilt_deg: float = 25.0      # shaft angle from straight down
    roll: float = 0.0           # wrist_roll (rad)
    label: str = ""             # for error messages: "LOOP_R[3] pair 2"


class IK:
    """A solver bound to one compiled scene (uses its own MjData)."""

    def __init__(self, scene: Scene, iters: int = 200, damping: float = 0.05):
        self.s = scene
        self.m = scene.model
        self.d = mujoco.MjData(self.m)
        self.iters = iters
        self.lam2 = damping ** 2
        self.adr = scene.qadr[:5]
        self.lo = scene.joint_range[:5, 0] + 1e-3
        self.hi = scene.joint_range[:5, 1] - 1e-3
        self._jt = np.zeros((3, self.m.nv))
        self._jb = np.zeros((3, self.m.nv))
        self.dof = self.m.jnt_dofadr[[self.m.joint(n).id for n in scene_joint_names()]]

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position and unit shaft direction (base->tip) for arm joints ``q`` (5,)."""
        self.d.qpos[self.adr] = q
        mujoco.mj_kinematics(self.m, self.d)
        tip = self.d.site_xpos[self.s.tip_site].copy()
        base = self.d.site_xpos[self.s.base_site].copy()
        v = tip - base
        return tip, v / np.linalg.norm(v)

    def solve(self, target: Target, q0: np.ndarray) -> np.ndarray:
        """Arm joints (5,) that put the hook on ``target``, starting from ``q0``; IKError if unreachable."""
        m, d = self.m, self.d
        q = np.clip(np.asarray(q0, dtype=np.float64).copy(), self.lo, self.hi)
        p_t = np.asarray(target.tip, dtype=np.float64)
        dz_t = -np.cos(np.radians(target.tilt_deg))
        w = np.array([1 / POS_TOL_M] * 3 + [1 / TILT_TOL, 1 / ROLL_TOL]) * 0.1
        for _ in range(self.iters):
            d.qpos[self.adr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            tip = d.site_xpos[self.s.tip_site]
            base = d.site_xpos[self.s.base_site]
            v = tip - base
            L = np.linalg.norm(v)
            u = v / L
            e = np.concatenate([p_t - tip, [dz_t - u[2], target.roll - q[4]]])
            if (np.abs(e[:3]) < POS_TOL_M / 4).all() and abs(e[3]) < TILT_TOL / 4 and abs(e[4]) < ROLL_TOL / 4:
                break
            mujoco.mj_jacSite(m, d, self._jt, None, self.s.tip_site)
            mujoco.mj_jacSite(m, d, self._jb, None, self.s.base_site)
            Jt = self._jt[:, self.dof]
            Jv = (Jt - self._jb[:, self.dof]) / L
            Jdz = Jv[2] - u[2] * (u @ Jv)
            J = np.vstack([Jt, Jdz, np.eye(5)[4]])
            Jw, ew = J * w[:, None], e * w
            dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + self.lam2 * np.eye(5), ew)
            step = np.linalg.norm(dq)
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, self.lo, self.hi)
        tip, u = self.fk(q)
        res_p = float(np.linalg.norm(p_t - tip))
        res_t = abs(dz_t - u[2])
        res_r = abs(target.roll - q[4])
        if res_p > POS_TOL_M or res_t > TILT_TOL or res_r > ROLL_TOL:
            raise IKError(
                f"IK target {target.label or '?'} unreachable: tip ({p_t[0]:+.3f}, {p_t[1]:+.3f}, {p_t[2]:+.3f}) m, "
                f"tilt {target.tilt_deg:.0f} deg, roll {target.roll:+.2f} rad; best pose misses by "
                f"{res_p * 1000:.1f} mm (tilt residual {res_t:.3f}, roll residual {res_r:.3f})")
        return q


def scene_joint_names():
    from rugbot.sim.scene import ARM_JOINTS
    return ARM_JOINTS
