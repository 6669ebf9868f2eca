"""A small synthetic frame table for tests and benchmarks -- NOT the paper's data.

Episodes cycle through the seven sub-actions with random segment lengths; every feature is a
class-specific level plus smooth noise, so a single frame is ambiguous at ``noise`` >~ 1 while
a window (or the motion) separates the classes. "real" clips zero the sim-only columns like
the real data path does (paper Table 1). It follows the frame-table contract of
:mod:`rugbot.features`, so everything downstream treats it like the real table.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS, N_FEATURES, REAL_ZERO_MASK
from rugbot.taxonomy import N_CLASSES


def _episode(rng, levels, frames, noise, seg=(6, 20)):
    labels = []
    c = int(rng.integers(N_CLASSES))
    while len(labels) < frames:
        labels += [c] * int(rng.integers(*seg))
        c = (c + 1) % N_CLASSES
    y = np.array(labels[:frames])
    e = rng.normal(size=(frames + 4, N_FEATURES))
    e = (e[:-4] + e[1:-3] + e[2:-2] + e[3:-1] + e[4:]) / np.sqrt(5)   # smooth (correlated) noise
    x = levels[y] + noise * e
    x[:, 2:4] = np.diff(x[:, 0:2], axis=0, prepend=x[:1, 0:2])        # velocities from positions
    return x.astype(np.float32), y


def frame_table(n_sim: int = 8, n_real: tuple[int, int, int] = (4, 2, 3), frames: int = 150,
                noise: float = 1.0, seed: int = 0) -> pd.DataFrame:
    """``n_sim`` sim episodes (split train) and ``n_real`` = (train, val, test) real clips."""
    rng = np.random.default_rng(seed)
    levels = rng.normal(size=(N_CLASSES, N_FEATURES))
    rows = []
    specs = [("sim", "sim", f"ep_{i:03d}", "train") for i in range(n_sim)]
    for split, n in zip(("train", "val", "test"), n_real):
        specs += [("real", "surrogate", f"clip_{split}_{i:02d}", split) for i in range(n)]
    for domain, source, ep, split in specs:
        x, y = _episode(rng, levels, frames, noise)
        if domain == "real":
            x[:, REAL_ZERO_MASK] = 0.0
        d = pd.DataFrame(x, columns=list(FEATURE_NAMES))
        d.insert(0, "label", y.astype(np.int64))
        d.insert(0, "split", split)
        d.insert(0, "frame", np.arange(frames, dtype=np.int64))
        d.insert(0, "episode", ep)
        d.insert(0, "source", source)
        d.insert(0, "domain", domain)
        rows.append(d)
    return pd.concat(rows, ignore_index=True)[list(FRAME_COLUMNS)]
