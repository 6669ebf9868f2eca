"""Evaluation (paper §2.1, §2.9): macro-F1, per-class precision / recall / F1, the confusion
matrix, and a 95% bootstrap interval over test clips.

Macro-F1 averages the per-class F1 over the classes present in the true or the predicted
labels -- exactly scikit-learn's ``f1_score(average="macro")`` (a class with no true and no
predicted frame is left out; a class with a zero denominator scores 0). Everything is computed
from the confusion matrix, which makes the clip bootstrap a cheap sum of per-clip matrices.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.taxonomy import N_CLASSES, NAMES


def confusion(y_true, y_pred, n_classes: int = N_CLASSES, normalize: bool = False) -> np.ndarray:
    """(C, C) counts, rows = true class, columns = predicted; ``normalize`` divides each row by its sum."""
    y_true = np.asarray(y_true, dtype=np.int64)
    y_pred = np.asarray(y_pred, dtype=np.int64)
    m = np.bincount(y_true * n_classes + y_pred, minlength=n_classes * n_classes).reshape(n_classes, n_classes)
    if normalize:
        s = m.sum(axis=1, keepdims=True)
        return np.divide(m, s, out=np.zeros(m.shape, dtype=np.float64), where=s > 0)
    return m


def _prf(m: np.ndarray):
    """Per-class precision, recall, F1 and a present-class mask from confusion matrices (..., C, C)."""
    tp = np.diagonal(m, axis1=-2, axis2=-1).astype(np.float64)
    support = m.sum(axis=-1)
    predicted = m.sum(axis=-2)
    prec = np.divide(tp, predicted, out=np.zeros_like(tp), where=predicted > 0)
    rec = np.divide(tp, support, out=np.zeros_like(tp), where=support > 0)
    denom = support + predicted
    f1 = np.divide(2 * tp, denom, out=np.zeros_like(tp), where=denom > 0)
    return prec, rec, f1, denom > 0


def macro_f1_from_confusion(m: np.ndarray) -> np.ndarray:
    _, _, f1, present = _prf(m)
    return (f1 * present).sum(axis=-1) / np.maximum(present.sum(axis=-1), 1)


def balanced_accuracy_from_confusion(m: np.ndarray) -> np.ndarray:
    """Mean recall over the classes with true frames (scikit-learn's ``balanced_accuracy_score``)."""
    _, rec, _, _ = _prf(m)
    support = m.sum(axis=-1) > 0
    return (rec * support).sum(axis=-1) / np.maximum(support.sum(axis=-1), 1)


def macro_f1(y_true, y_pred, n_classes: int = N_CLASSES) -> float:
    """Macro-F1 over the classes present in y_true or y_pred (equals scikit-learn's)."""
    return float(macro_f1_from_confusion(confusion(y_true, y_pred, n_classes)))


def per_class(y_true, y_pred, n_classes: int = N_CLASSES, names=NAMES) -> pd.DataFrame:
    """One row per class: precision, recall, F1, support."""
    m = confusion(y_true, y_pred, n_classes)
    p, r, f1, _ = _prf(m)
    return pd.DataFrame({"class": list(names)[:n_classes], "precision": p, "recall": r, "f1": f1,
                         "support": m.sum(axis=1)})


def bootstrap_ci(y_true, y_pred, clips, n_boot: int = 1000, seed: int = 0, level: float = 0.95,
                 n_classes: int = N_CLASSES, stat=macro_f1_from_confusion) -> tuple[float, float]:
    """Percentile interval of macro-F1 (or another ``stat`` of confusion matrices (..., C, C)) when
    the test *clips* are resampled with replacement.

    Frames of a clip are correlated, so clips (not frames) are the unit that is resampled.
    Returns (nan, nan) when ``n_boot`` is 0.
    """
    if n_boot <= 0:
        return (float("nan"), float("nan"))
    y_true = np.asarray(y_true, dtype=np.int64)
    y_pred = np.asarray(y_pred, dtype=np.int64)
    ids, clip_of = np.unique(np.asarray(clips), return_inverse=True)
    per_clip = np.bincount(clip_of * n_classes * n_classes + y_true * n_classes + y_pred,
                           minlength=len(ids) * n_classes * n_classes).reshape(len(ids), n_classes * n_classes)
    rng = np.random.default_rng(seed)
    counts = np.stack([np.bincount(rng.integers(0, len(ids), len(ids)), minlength=len(ids)) for _ in range(n_boot)])
    boot = (counts @ per_clip).reshape(n_boot, n_classes, n_classes)
    values = stat(boot)
    a = (1 - level) / 2
    lo, hi = np.quantile(values, [a, 1 - a])
    return (float(lo), float(hi))


def evaluate(y_true, y_pred, clips=None, n_boot: int = 0, seed: int = 0) -> dict:
    """All metrics of one prediction set, JSON-friendly."""
    out = {
        "macro_f1": macro_f1(y_true, y_pred),
        "n": int(len(y_true)),
        "per_class": per_class(y_true, y_pred).to_dict(orient="list"),
        "confusion": confusion(y_true, y_pred).tolist(),
    }
    if clips is not None and n_boot > 0:
        out["ci95"] = list(bootstrap_ci(y_true, y_pred, clips, n_boot, seed))
    return out
