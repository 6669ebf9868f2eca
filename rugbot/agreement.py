"""Inter-rater agreement of two annotators' frame labels of the same clip.

* **Cohen's kappa** (Cohen, 1960): (p_o - p_e) / (1 - p_e) from the confusion matrix of the two
  annotators' frame labels;
* **boundary offsets**: the signed distance from each boundary of annotator a to the nearest
  boundary of annotator b with the same (from, to) pair.

A boundary is the first frame of every segment but the first (:func:`rugbot.sequences.runs_of`).
"""
from __future__ import annotations

import numpy as np

from rugbot.metrics import confusion
from rugbot.segments import check_pair
from rugbot.sequences import runs_of
from rugbot.taxonomy import N_CLASSES


def cohen_kappa(a, b, n_classes: int = N_CLASSES) -> float:
    """Cohen's kappa of two annotators' frame labels: (p_o - p_e) / (1 - p_e), p_o the observed
    agreement (trace of the confusion matrix / n), p_e the agreement expected from the two label
    marginals. NaN when p_e = 1 (both used one and the same class only: undefined, as scikit-learn)."""
    x, y = check_pair(a, b, n_classes, names=("a", "b"))
    m = confusion(x, y, n_classes).astype(np.float64)
    n = m.sum()
    po = np.trace(m) / n
    pe = float(m.sum(axis=1) @ m.sum(axis=0)) / n ** 2
    return float("nan") if pe >= 1 else float((po - pe) / (1 - pe))


def boundary_offsets(a, b, n_classes: int = N_CLASSES) -> np.ndarray:
    """(n_boundaries of a,) float: for each boundary of annotator a (frame t_a, transition
    from -> to), t_b - t_a for the nearest boundary t_b of annotator b with the same (from, to)
    pair (the earlier one on a tie); NaN if b has no such boundary in the clip."""
    x, y = check_pair(a, b, n_classes, names=("a", "b"))
    ta, tb = runs_of(x)[0][1:], runs_of(y)[0][1:]            # boundaries: frames t >= 1 where the label changes
    out = np.full(len(ta), np.nan)
    for i, t in enumerate(ta):
        same = tb[(y[tb - 1] == x[t - 1]) & (y[tb] == x[t])]
        if same.size:
            d = same - t
            out[i] = d[np.argmin(np.abs(d))]                   # tb sorted: argmin takes the earlier on a tie
    return out
