"""Geometry of the miniature warp, shared by the simulator, the surrogate scene and the tracker.

Frame convention (both domains): the warp frame lies flat under the overhead camera. In the
image, warp threads run top to bottom; the weaver sits at the bottom edge. Normalised
coordinates are taken in the warp-frame bounding box of the image: x = 0 at the left edge,
1 at the right; y = 0 at the far (top) edge, 1 at the near (bottom) edge. PULL therefore moves
toward larger y, and ADVANCE moves to the pair on the right (larger x).

In the world (MuJoCo) frame the warp is centred at ``origin``, its plane is z = origin z,
world +x is image right and world +y is image up (away from the weaver).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rugbot import features
from rugbot.params import WarpParams


@dataclass(frozen=True)
class Warp:
    p: WarpParams

    @property
    def pair_centres_m(self) -> np.ndarray:
        """x of each pair centre, metres, relative to the frame centre (left to right)."""
        n = self.p.n_pairs
        return (np.arange(n) - (n - 1) / 2) * self.p.pair_pitch_m

    @property
    def thread_x_m(self) -> np.ndarray:
        """x of every thread (left, right of pair 0, then pair 1, ...), metres from the frame centre."""
        c = self.pair_centres_m
        g = self.p.thread_gap_m / 2
        return np.stack([c - g, c + g], axis=1).ravel()

    def to_norm_x(self, x_m):
        return np.asarray(x_m) / self.p.frame_width_m + 0.5

    def to_norm_y(self, y_m):
        """World y (up in the image) -> normalised y (down in the image)."""
        return 0.5 - np.asarray(y_m) / self.p.frame_height_m

    def from_norm(self, x, y):
        """Normalised (x, y) -> metres (x, y) relative to the frame centre."""
        return ((np.asarray(x) - 0.5) * self.p.frame_width_m, (0.5 - np.asarray(y)) * self.p.frame_height_m)

    @property
    def thread_x_norm(self) -> np.ndarray:
        return self.to_norm_x(self.thread_x_m)

    @property
    def knot_row_y_m(self) -> float:
        return float(self.from_norm(0.5, self.p.knot_row_y)[1])

    def engaged(self, x_norm, y_norm) -> np.ndarray:
        """The shared engagement rule (see :func:`rugbot.features.engaged`)."""
        y0 = self.p.knot_row_y
        return features.engaged(x_norm, y_norm, self.thread_x_norm,
                                (y0 - self.p.engage_band, y0 + self.p.engage_band), self.p.engage_radius)
