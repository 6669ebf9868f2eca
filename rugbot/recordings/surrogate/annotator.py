"""The surrogate annotator: boundary files as a person marking the clip would write them."""
from __future__ import annotations

import numpy as np


def annotate(labels: np.ndarray, rng: np.random.Generator, jitter: int, segment=None) -> list[tuple[int, int, int]]:
    """Boundary rows (start, end, label) of a per-frame label array, each inner boundary moved by a few frames.

    Human annotators place a boundary within a few frames of where another would (the frame
    where a loop "starts" is a judgement); segments keep at least one frame. ``segment`` (per-frame
    segment ids) keeps a redone loop as its own row (LOOP_R twice), as an annotator would mark it.
    """
    n = len(labels)
    seg = labels if segment is None else np.asarray(segment)
    cuts = [0] + [i for i in range(1, n) if seg[i] != seg[i - 1]] + [n]
    starts = [0]
    for b in cuts[1:-1]:
        nb = b + int(np.clip(np.round(rng.normal(0, jitter / 2)), -jitter, jitter)) if jitter else b
        nb = max(starts[-1] + 1, nb)
        starts.append(nb)
    rows = []
    for i, s in enumerate(starts):
        e = (starts[i + 1] - 1) if i + 1 < len(starts) else n - 1
        e = max(e, s)
        rows.append((s, min(e, n - 1), int(labels[cuts[i]])))
    # a boundary pushed past the next one: keep the rows consistent and inside the clip
    out = []
    for s, e, lab in rows:
        if out and s <= out[-1][1]:
            s = out[-1][1] + 1
        if s <= e and s < n:
            out.append((s, e, lab))
    if out[-1][1] != n - 1:
        out[-1] = (out[-1][0], n - 1, out[-1][2])
    return out

