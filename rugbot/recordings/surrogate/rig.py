"""The instrumented hook of §3.2: three ArUco-marked fins at 120 deg on the shaft, orange tape near the tip.

The geometry here is what a user measures once for their own rig; :func:`tip_in_marker` is the
number the tracker needs from it (where the tip lies in each marker's own plane).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Rig:
    """The instrumented hook. Lengths in metres, measured from the hook tip along the shaft."""

    shaft_length: float = 0.080    # metal shaft of a large (6 mm) rug-knotting crochet hook
    shaft_radius: float = 0.003    # 6 mm hook: the size used for thick rug yarn
    handle_length: float = 0.070   # a plastic handle, held in the palm
    handle_radius: float = 0.0055
    tape: tuple[float, float] = (0.012, 0.030)  # orange tape band: close to the tip, clear of the hand
    fin_span: tuple[float, float] = (0.040, 0.068)  # fins sit on the shaft between tape and fingers
    fin_height: float = 0.027      # radial extent of a fin: carries an 24 mm marker with a margin
    fin_thickness: float = 0.0015  # 1.5 mm printed plastic
    fin_angles_deg: tuple[float, float, float] = (0.0, 120.0, 240.0)  # paper §3.2: fins at 120 deg
    marker_side: float = 0.024     # printed square incl. a 1-cell white quiet zone
    marker_pixels: int = 6         # DICT_4X4: 4x4 data bits + 1-bit black border = 6 cells
    quiet_cells: int = 1           # white margin (cells) around the black border, needed to detect


def marker_image(dictionary: str, marker_id: int, rig: Rig, px_per_cell: int = 16) -> np.ndarray:
    """The printed marker (RGB uint8): the ArUco image plus its white quiet zone."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    img = cv2.aruco.generateImageMarker(d, int(marker_id), rig.marker_pixels * px_per_cell, borderBits=1)
    q = rig.quiet_cells * px_per_cell
    img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    return np.repeat(img[:, :, None], 3, axis=2)


def _fin_frame(rig: Rig, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (shaft axis a, radial r, fin normal n) of fin k in the hook body frame."""
    th = math.radians(rig.fin_angles_deg[k])
    a = np.array([1.0, 0.0, 0.0])
    r = np.array([0.0, math.cos(th), math.sin(th)])
    return a, r, np.cross(a, r)


def _marker_centre(rig: Rig, k: int) -> np.ndarray:
    a, r, n = _fin_frame(rig, k)
    x = 0.5 * (rig.fin_span[0] + rig.fin_span[1])
    rc = rig.shaft_radius + 0.5 * rig.fin_height
    return x * a + rc * r + (0.5 * rig.fin_thickness + 0.0002) * n


def tip_in_marker(rig: Rig, k: int) -> tuple[float, float]:
    """Where the hook tip lies in the marker's own plane coordinates.

    Coordinates (u, v) are those of the detected black square: corner 0 (top-left of the
    printed marker) = (0, 0), corner 1 = (1, 0), corner 2 = (1, 1), corner 3 = (0, 1). The fin
    plane contains the shaft axis, so the tip lies in the marker's plane and the marker's
    image homography maps (u, v) of the tip straight to its pixel.

    On a box face MuJoCo maps texture u to the geom's +x and the texture's top row to +y; the
    marker geom's +x is the shaft axis, +y the fin's radial direction.
    """
    c = _marker_centre(rig, k)
    a, r, _ = _fin_frame(rig, k)
    d = -c  # the tip is the body origin
    S = rig.marker_side
    u_tex, v_tex = float(d @ a) / S + 0.5, 0.5 - float(d @ r) / S
    cells = rig.marker_pixels + 2 * rig.quiet_cells
    b = rig.quiet_cells / cells
    return (u_tex - b) / (1 - 2 * b), (v_tex - b) / (1 - 2 * b)
