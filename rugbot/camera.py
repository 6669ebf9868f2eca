"""The one pinhole camera model, shared by the simulator's overhead camera and the surrogate's.

Both domains turn a 3-D hook tip into a pixel the same way: MuJoCo's camera convention for the
pose (the camera looks along its own -z axis, image up is its +y) and OpenCV's convention for
pixels (u right, v down, the centre of the top-left pixel at (0, 0), so the optical axis falls on
((width - 1) / 2, (height - 1) / 2) -- where MuJoCo's renderer puts it). The tracker measures
rendered pixels in that convention, and features are normalised to the warp-frame box measured
in the same image, so a point's normalised position does not depend on which camera drew it,
only on where the camera stands.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pinhole:
    pos: tuple[float, float, float]     # camera centre, world (m)
    xmat: np.ndarray                    # (3, 3): columns are the camera's x, y, z axes in the world
    fovy_deg: float                     # vertical field of view
    width: int
    height: int

    @classmethod
    def overhead(cls, height_m: float, fovy_deg: float, width: int, height: int, z0: float = 0.0) -> "Pinhole":
        """A camera ``height_m`` above the plane z = ``z0``, straight down, image up = world +y."""
        return cls((0.0, 0.0, z0 + height_m), np.eye(3), float(fovy_deg), int(width), int(height))

    @property
    def f_px(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)

    def project(self, p_world) -> np.ndarray:
        """World points (..., 3) -> pixels (..., 2), OpenCV convention (pixel centres at integers)."""
        pc = (np.asarray(p_world, dtype=np.float64) - np.asarray(self.pos)) @ np.asarray(self.xmat)
        depth = -pc[..., 2]
        u = 0.5 * (self.width - 1) + self.f_px * pc[..., 0] / depth
        v = 0.5 * (self.height - 1) - self.f_px * pc[..., 1] / depth
        return np.stack([u, v], axis=-1)
