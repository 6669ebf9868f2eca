"""Real-domain features of one tracked clip (paper Table 1, §3.4).

hook_x, hook_y from the track, normalised to the warp-frame box; hook_vx, hook_vy its per-frame
difference; hook_engaged by the simulator's own rule (:meth:`rugbot.warp.Warp.engaged`) applied
to the tracked position; orientation, gripper and the five joints zero. Frames the tracker could
not cover hold the last tracked position (the paper does not say; this keeps every labelled
frame, so windows stay consecutive), and their velocity is then zero.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.features import FEATURE_NAMES
from rugbot.warp import Warp


def features_from_track(track: pd.DataFrame, warp: Warp) -> np.ndarray:
    """(n, 13) float32 features of one tracked clip (Table 1: the sim-only columns are zero)."""
    xy = track[["x", "y"]].astype(float).copy()
    xy = xy.ffill().bfill().to_numpy()
    if not np.isfinite(xy).all():
        xy = np.nan_to_num(xy, nan=0.5)
    v = np.vstack([np.zeros((1, 2)), np.diff(xy, axis=0)])
    f = np.zeros((len(xy), len(FEATURE_NAMES)), dtype=np.float32)
    ix = {n: i for i, n in enumerate(FEATURE_NAMES)}
    f[:, ix["hook_x"]], f[:, ix["hook_y"]] = xy[:, 0], xy[:, 1]
    f[:, ix["hook_vx"]], f[:, ix["hook_vy"]] = v[:, 0], v[:, 1]
    f[:, ix["hook_engaged"]] = warp.engaged(xy[:, 0], xy[:, 1])
    return f


def with_tracker_noise(track: pd.DataFrame, sd_mm: float, warp: Warp, rng: np.random.Generator) -> pd.DataFrame:
    """``track`` with Gaussian noise of ``sd_mm`` (per axis, mm at the warp) on every tracked position
    (params ``assumptions.tracker_noise_mm``; frames the tracker missed stay missing)."""
    out = track.copy()
    for col, size_m in (("x", warp.p.frame_width_m), ("y", warp.p.frame_height_m)):
        v = out[col].astype(float).to_numpy()
        out[col] = v + rng.normal(0.0, sd_mm / 1000.0 / size_m, len(v))   # NaN + noise stays NaN
    return out


def features_with_orientation(track: pd.DataFrame, warp: Warp) -> np.ndarray:
    """Option (not in the paper): hook_dx, hook_dy from the ArUco pose (tip-to-handle, image), held between detections."""
    f = features_from_track(track, warp)
    d = track[["handle_dx", "handle_dy"]].astype(float).ffill().fillna(0.0).to_numpy()
    ix = {n: i for i, n in enumerate(FEATURE_NAMES)}
    f[:, ix["hook_dx"]], f[:, ix["hook_dy"]] = d[:, 0], d[:, 1]
    return f
