"""Sliding windows of width W = 2k+1 centred on every labelled frame (paper §2.1, §3.4).

A window is never copied out of the frame table: :class:`Windows` holds the feature matrix
once, ``features`` (n_frames, F) float32, and an index array ``index`` (n, W) int64 whose row
``i`` lists the frames of window ``i``. Edge padding repeats the first / last frame of the
window's own episode (clip), so a window never reaches into the neighbouring episode::

    episode  a a a a b b b           W = 3 (k = 1)
    row      0 1 2 3 4 5 6
    index    [0 0 1] [0 1 2] [1 2 3] [2 3 3] [4 4 5] [4 5 6] [5 6 6]

Training gathers ``features[index[batch]]`` -> (batch, W, F) per batch. Only the 143-d
flattened form for logistic regression (:meth:`Windows.flat`) materialises every window:
n x W*F float32, about 170 MB for the paper's 295K training windows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from rugbot.features import FEATURE_NAMES, FrameTableError
from rugbot.sequences import runs_of


def episode_runs(keys: np.ndarray, name: str = "frame table") -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) row of the episode each row belongs to.

    ``keys`` is one episode id per row; the rows of an episode must be contiguous (the
    frame-table contract sorts by episode, frame). Refuses an episode split into two runs.
    """
    starts, ends, run_keys = runs_of(keys)
    if len(set(run_keys.tolist())) != len(run_keys):
        seen, dup = set(), None
        for k in run_keys.tolist():
            if k in seen:
                dup = k
                break
            seen.add(k)
        raise FrameTableError(f"{name}: episode {dup!r} is not contiguous (its rows appear in two places; sort by episode, frame)")
    lengths = ends - starts
    return np.repeat(starts, lengths), np.repeat(ends, lengths)


def window_index(keys: np.ndarray, width: int, name: str = "frame table") -> np.ndarray:
    """(n, W) int64 row indices of the window centred on every row, edge-padded per episode."""
    if width < 1 or width % 2 != 1:
        raise ValueError(f"window width must be odd and >= 1 (W = 2k+1), got {width}")
    k = width // 2
    start, end = episode_runs(keys, name)
    rows = np.arange(len(start), dtype=np.int64)[:, None] + np.arange(-k, k + 1, dtype=np.int64)[None, :]
    return np.clip(rows, start[:, None], end[:, None] - 1)


def episode_keys(df: pd.DataFrame) -> np.ndarray:
    """One key per row that tells episodes apart across domains ("sim/ep_003", "real/clip_07")."""
    return (df["domain"].astype(str) + "/" + df["episode"].astype(str)).to_numpy()


@dataclass(frozen=True)
class Windows:
    """Windows as index views: ``features`` (n_frames, F) float32 and ``index`` (n, W) int64."""

    features: np.ndarray
    index: np.ndarray

    def __post_init__(self):
        if self.features.ndim != 2 or self.features.dtype != np.float32:
            raise ValueError(f"features must be a 2-d float32 array, got {self.features.dtype} {self.features.shape}")
        if self.index.ndim != 2 or self.index.shape[1] % 2 != 1:
            raise ValueError(f"index must be (n, W) with odd W, got {self.index.shape}")
        if len(self.index) and (self.index.min() < 0 or self.index.max() >= len(self.features)):
            raise ValueError("index points outside the feature matrix")

    def __len__(self) -> int:
        return len(self.index)

    @property
    def width(self) -> int:
        return self.index.shape[1]

    @property
    def k(self) -> int:
        return self.width // 2

    @property
    def n_features(self) -> int:
        return self.features.shape[1]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape the windows would have if materialised: (n, W, F)."""
        return (len(self), self.width, self.n_features)

    def batch(self, rows) -> np.ndarray:
        """Materialise the windows ``rows`` only: (len(rows), W, F)."""
        return self.features[self.index[rows]]

    def center(self) -> np.ndarray:
        """The centre frame of every window: (n, F) -- the per-frame (13-d) input."""
        return self.features[self.index[:, self.k]]

    def flat(self) -> np.ndarray:
        """Every window flattened to W*F (143-d for W=11): materialises n x W*F float32."""
        return self.features[self.index].reshape(len(self), -1)

    def subset(self, rows) -> "Windows":
        """The windows ``rows`` (an index or boolean array), sharing the same feature matrix."""
        return Windows(self.features, self.index[rows])


def from_frame_table(df: pd.DataFrame, width: int, mask: np.ndarray | None = None,
                     name: str = "frame table") -> Windows:
    """One window per row of a frame table (every row is a labelled frame).

    ``mask`` (length F, 0/1) multiplies the feature columns: the ablation masks of
    :func:`rugbot.features.ablation_mask` zero whole groups in training and at test time alike.
    """
    x = df[list(FEATURE_NAMES)].to_numpy(dtype=np.float32)
    if mask is not None:
        mask = np.asarray(mask, dtype=np.float32)
        if mask.shape != (x.shape[1],):
            raise ValueError(f"feature mask must have length {x.shape[1]}, got shape {mask.shape}")
        x = x * mask[None, :]
    return Windows(np.ascontiguousarray(x), window_index(episode_keys(df), width, name))
