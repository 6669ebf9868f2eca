"""Runs of equal values in a 1-d sequence: the package's one run-length helper.

A *run* is a maximal stretch of equal values. :func:`runs_of` gives every run as
``(starts, ends, values)``, numpy arrays of one entry a run, with ``ends`` **exclusive**
(``values[i]`` fills ``labels[starts[i]:ends[i]]``, as Python slices do). A caller that needs
inclusive last frames (a boundary file's ``end_frame``) subtracts 1 itself.
"""
from __future__ import annotations

import numpy as np


def runs_of(values, *within) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(starts, ends, values)`` of the runs of equal values of the 1-d ``values``, in order.

    ``starts`` and ``ends`` are int64 row indices, ``ends`` exclusive; ``values`` is
    ``values[starts]``. Each array of ``within`` (as long as ``values``, e.g. the episode id of
    every row) also ends a run where it changes, so no run crosses from one episode into the
    next. An empty sequence has no runs (three empty arrays).
    """
    v = np.asarray(values)
    n = len(v)
    change = v[1:] != v[:-1]
    for k in within:
        k = np.asarray(k)
        change = change | (k[1:] != k[:-1])
    cut = np.flatnonzero(change) + 1
    starts = np.concatenate([[0], cut]).astype(np.int64) if n else np.zeros(0, np.int64)
    ends = np.concatenate([cut, [n]]).astype(np.int64) if n else np.zeros(0, np.int64)
    return starts, ends, v[starts]
