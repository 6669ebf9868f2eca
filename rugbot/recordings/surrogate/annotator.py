"""The surrogate annotator: boundary files as a person marking the clip would write them."""
from __future__ import annotations

import numpy as np

from rugbot.sequences import runs_of


def annotate(labels: np.ndarray, rng: np.random.Generator, jitter: int, segment=None) -> list[tuple[int, int, int]]:
    """Boundary rows (start, end, label) of a per-frame label array, each inner boundary moved by a few frames.

    Human annotators place a boundary within a few frames of where another would (the frame
    where a loop "starts" is a judgement); segments keep at least one frame. ``segment`` (per-frame
    segment ids) keeps a redone loop as its own row (LOOP_R twice), as an annotator would mark it.
    """
    n = len(labels)
    seg = labels if segment is None else np.asarray(segment)
    cuts = runs_of(seg)[0].tolist() + [n]
    offsets = [int(np.clip(np.round(rng.normal(0, jitter / 2)), -jitter, jitter)) if jitter else 0 for _ in cuts[1:-1]]
    return _rows(labels, cuts, offsets)


def annotate_late(labels: np.ndarray, rng: np.random.Generator, delay_frames: float, sd_frames: float) -> list[tuple[int, int, int]]:
    """Boundary rows of a second annotator who marks each boundary late, by a reaction time.

    A person who presses a key when they see the next sub-action begin, while the clip plays,
    marks it ``delay_frames`` late on average, spread by ``sd_frames`` (their reaction time
    varies); the offset is bounded to 3 sd around the delay. Segments keep at least one frame.
    """
    labels = np.asarray(labels)
    n = len(labels)
    cuts = runs_of(labels)[0].tolist() + [n]
    lo, hi = delay_frames - 3 * sd_frames, delay_frames + 3 * sd_frames
    offsets = [int(np.round(np.clip(delay_frames + rng.normal(0, sd_frames) if sd_frames else delay_frames, lo, hi)))
               for _ in cuts[1:-1]]
    return _rows(labels, cuts, offsets)


def _rows(labels: np.ndarray, cuts: list[int], offsets: list[int]) -> list[tuple[int, int, int]]:
    """Rows (start, end, label) of the segments between ``cuts``, each inner cut moved by its offset."""
    n = len(labels)
    starts = [0]
    for b, off in zip(cuts[1:-1], offsets):
        nb = max(starts[-1] + 1, b + off)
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

