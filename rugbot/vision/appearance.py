"""Offline appearance baseline: HOG descriptors + the linear probe. Not in the paper.

It needs no download, so Table 2 always has one vision row measured here. Each frame is turned
to grey, resized to ``hog_size`` (default 128x96, keeps the 4:3 frame shape) and described by a
histogram of oriented gradients (Dalal & Triggs 2005, the usual parameters): centred [-1, 0, 1]
gradients, 9 unsigned orientation bins over 0-180 degrees with linear vote interpolation between
neighbouring bins, 8x8-pixel cells, 2x2-cell blocks with a stride of one cell, L2-Hys block
normalisation (clip 0.2) -- giving (W/8-1)(H/8-1)*36 values (5,940 at 128x96). It sees edges and
their orientations (hook, hand, yarn, warp), not colour. OpenCV 5 no longer ships
``cv2.HOGDescriptor`` and scikit-image is not a dependency, so the descriptor is written out
here in NumPy (``hog``); it is tested against hand-computed cases in ``tests/test_vision.py``.
"""
from __future__ import annotations

import numpy as np

HOG_CELL, HOG_BLOCK, HOG_BINS = 8, 16, 9


def hog_dim(size: tuple[int, int]) -> int:
    w, h = size
    return (w // HOG_CELL - 1) * (h // HOG_CELL - 1) * 4 * HOG_BINS


def hog(grey: np.ndarray, cell: int = HOG_CELL, bins: int = HOG_BINS, clip: float = 0.2) -> np.ndarray:
    """HOG of grey images (b, H, W) (H, W multiples of ``cell``) -> (b, (H/cell-1)(W/cell-1)*4*bins) float32."""
    g = np.asarray(grey, np.float32)
    if g.ndim == 2:
        g = g[None]
    b, H, W = g.shape
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[:, :, 1:-1] = g[:, :, 2:] - g[:, :, :-2]                     # centred [-1, 0, 1]
    gy[:, 1:-1, :] = g[:, 2:, :] - g[:, :-2, :]
    mag = np.hypot(gx, gy)
    ang = np.rad2deg(np.arctan2(gy, gx)) % 180.0                    # unsigned orientation
    pos = ang / (180.0 / bins) - 0.5                                # bin centres at (k + 0.5) * 20 deg
    lo = np.floor(pos).astype(np.int64)
    w_hi = (pos - lo).astype(np.float32)
    hc, wc = H // cell, W // cell
    cell_of = ((np.arange(H) // cell)[:, None] * wc + (np.arange(W) // cell)[None, :])           # (H, W)
    base = (np.arange(b)[:, None, None] * (hc * wc) + cell_of[None]) * bins                     # (b, H, W)
    n = b * hc * wc * bins
    hist = (np.bincount((base + lo % bins).ravel(), (mag * (1 - w_hi)).ravel(), n)
            + np.bincount((base + (lo + 1) % bins).ravel(), (mag * w_hi).ravel(), n))
    hist = hist.reshape(b, hc, wc, bins).astype(np.float32)
    blocks = np.concatenate([hist[:, :-1, :-1], hist[:, :-1, 1:], hist[:, 1:, :-1], hist[:, 1:, 1:]], axis=-1)
    eps = 1e-6
    v = blocks / np.sqrt((blocks ** 2).sum(-1, keepdims=True) + eps ** 2)          # L2
    v = np.minimum(v, clip)                                                        # -Hys
    v = v / np.sqrt((v ** 2).sum(-1, keepdims=True) + eps ** 2)
    return v.reshape(b, -1).astype(np.float32)


class HogEncoder:
    """``encoder(list of RGB images) -> (b, hog_dim)`` float32."""

    def __init__(self, size: tuple[int, int] = (128, 96)):
        self.size = (int(size[0]), int(size[1]))

    def __call__(self, images) -> np.ndarray:
        import cv2

        grey = np.stack([cv2.resize(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY), self.size,
                                    interpolation=cv2.INTER_AREA) for rgb in images])
        return hog(grey)


def hog_features(frames, size=(128, 96), batch_size: int = 64, progress: bool = True):
    """HOG descriptors of every row of ``frames`` (cached like the SigLIP embeddings)."""
    from rugbot.vision.store import cached_features

    key = {"hog": [list(size), HOG_CELL, HOG_BLOCK, HOG_BINS, "l2hys-0.2", "v1"], "cv2": __import__("cv2").__version__}
    return cached_features("hog", key, frames, lambda: HogEncoder(size), batch_size=batch_size,
                           progress=progress, desc="HOG descriptors")
