"""Segment-level evaluation of per-frame predictions.

Everything here is plain numpy, written from the definitions below. Labels are 1-d integer
arrays of class ids 0..C-1 (``rugbot.taxonomy``); a *segment* is a maximal run of equal labels,
``(label, start, end)`` with ``end`` exclusive (:func:`rugbot.sequences.runs_of`). Frame-wise
macro-F1 is in :mod:`rugbot.metrics`; the FSM decoder in :mod:`rugbot.decoding`; annotator
agreement in :mod:`rugbot.agreement`. The label checks here (:func:`check_labels`,
:func:`check_pair`, :func:`clip_groups`) are shared with both.

* **Edit score** (Lea et al., "Segmental spatiotemporal CNNs for fine-grained action
  segmentation", ECCV 2016; as evaluated by MS-TCN, Farha & Gall, CVPR 2019)::

      Edit = 1 - Levenshtein(seg labels of y_pred, seg labels of y_true) / max(n_pred_segs, n_true_segs)

  with unit-cost insertions, deletions and substitutions. MS-TCN reports it x100; we report the
  fraction in [0, 1], like macro-F1.
* **F1@k** (Lea et al., "Temporal convolutional networks for action segmentation and
  detection", CVPR 2017; MS-TCN's ``eval.py``): predicted segments are taken in temporal order;
  each is compared, by frame IoU, with every true segment of the *same label* and paired with the
  best one (the earliest on a tie). It is a true positive when that IoU >= k and that true
  segment has not been matched yet (it is then marked matched), else a false positive. False
  negatives are the true segments never matched. P = tp/(tp+fp), R = tp/(tp+fn),
  F1 = 2PR/(P+R), and 0 when tp = 0. There is no background class: every class counts.
  Over several clips (``segment_scores``) tp/fp/fn are summed before F1 is taken, as MS-TCN's
  evaluation accumulates them; Edit is the mean of the per-clip scores.
* **Boundary latency**: for each true boundary t (new class b), the frames from t to the first
  prediction of b inside that true segment; NaN when b is never predicted there.
* **Top confusions**: the largest off-diagonal entries of the row-normalised confusion matrix.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.metrics import confusion
from rugbot.sequences import runs_of
from rugbot.taxonomy import N_CLASSES, NAMES

DEFAULT_OVERLAPS = (0.10, 0.25, 0.50)


# --------------------------------------------------------------------------- input checks

def check_labels(x, name: str, n_classes: int | None = N_CLASSES) -> np.ndarray:
    """A checked (T,) int64 label array: 1-d, non-empty, integer-valued, in 0..n_classes-1."""
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d label array, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name}: empty label sequence")
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name}: labels must be integer class ids (got dtype {a.dtype})")
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(f"{name}: labels must be integer class ids (got non-integer or NaN values)")
    a = a.astype(np.int64)
    if n_classes is not None and (a.min() < 0 or a.max() >= n_classes):
        bad = a[(a < 0) | (a >= n_classes)][0]
        raise ValueError(f"{name}: label {bad} is outside 0..{n_classes - 1}")
    return a


def check_pair(y_true, y_pred, n_classes: int | None = N_CLASSES, names=("y_true", "y_pred")):
    """Two checked label arrays of equal length."""
    a = check_labels(y_true, names[0], n_classes)
    b = check_labels(y_pred, names[1], n_classes)
    if len(a) != len(b):
        raise ValueError(f"{names[1]}: length {len(b)} does not match {names[0]} (length {len(a)})")
    return a, b


def clip_groups(clips, n: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Clip ids in order of first appearance and, for each, the indices of its frames (in order)."""
    c = np.asarray(clips)
    if c.ndim != 1:
        raise ValueError(f"clips: expected a 1-d array of clip ids, got shape {c.shape}")
    if len(c) != n:
        raise ValueError(f"clips: length {len(c)} does not match the labels (length {n})")
    if n == 0:
        raise ValueError("clips: empty")
    ids, first, inv = np.unique(c, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")                   # clips by first appearance
    rank = np.empty(len(ids), dtype=np.int64)
    rank[order] = np.arange(len(ids))
    inv = rank[inv.reshape(-1)]
    frames = np.argsort(inv, kind="stable")                    # stable: frame order kept per clip
    groups = np.split(frames, np.cumsum(np.bincount(inv, minlength=len(ids)))[:-1])
    return ids[order], groups


def _overlaps(overlaps) -> tuple[float, ...]:
    ks = tuple(float(k) for k in overlaps)
    if not ks:
        raise ValueError("overlaps: at least one IoU threshold is needed")
    for k in ks:
        if not 0 < k <= 1:
            raise ValueError(f"overlaps: IoU threshold {k} is not in (0, 1]")
    keys = [_f1_key(k) for k in ks]
    if len(set(keys)) != len(keys):
        raise ValueError(f"overlaps: thresholds {ks} give duplicate column names {keys}")
    return ks


def _f1_key(k: float) -> str:
    """0.1 -> 'f1@10', 0.25 -> 'f1@25' (the threshold in percent, as MS-TCN's tables name it)."""
    pct = 100 * k
    return f"f1@{int(round(pct))}" if abs(pct - round(pct)) < 1e-9 else f"f1@{pct:g}"


# --------------------------------------------------------------------------- segments and metrics

def segments(labels) -> list[tuple[int, int, int]]:
    """Runs of equal labels as ``(label, start, end)``, ``end`` exclusive, in temporal order."""
    starts, ends, values = runs_of(check_labels(labels, "labels", n_classes=None))
    return [(int(v), int(s), int(e)) for v, s, e in zip(values, starts, ends)]


def _levenshtein(a: list[int], b: list[int]) -> int:
    """Unit-cost edit distance (insert, delete, substitute) between two sequences."""
    prev = np.arange(len(b) + 1)                               # distances from a[:0]
    for i, x in enumerate(a, start=1):
        cur = np.empty_like(prev)
        cur[0] = i
        for j, y in enumerate(b, start=1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y))
        prev = cur
    return int(prev[-1])


def edit_score(y_true, y_pred, n_classes: int = N_CLASSES) -> float:
    """Segmental edit score in [0, 1]: 1 - Levenshtein(pred segment labels, true segment labels)
    / max(number of pred segments, number of true segments). MS-TCN reports this x100; this is
    the fraction (like macro-F1)."""
    a, b = check_pair(y_true, y_pred, n_classes)
    st = [s[0] for s in segments(a)]
    sp = [s[0] for s in segments(b)]
    return 1.0 - _levenshtein(sp, st) / max(len(sp), len(st))


def f1_at_k_counts(y_true, y_pred, overlap: float, n_classes: int = N_CLASSES) -> tuple[int, int, int]:
    """(tp, fp, fn) of segmental F1@k at IoU threshold ``overlap`` (MS-TCN's matching: each
    predicted segment, in order, pairs with its best-IoU same-label true segment; TP when the IoU
    is >= overlap and that true segment is still unmatched, FP otherwise; FN = unmatched true
    segments)."""
    (k,) = _overlaps([overlap])
    a, b = check_pair(y_true, y_pred, n_classes)
    true = np.array(segments(a))                               # (n_true, 3): label, start, end
    hit = np.zeros(len(true), dtype=bool)
    tp = fp = 0
    for lab, s, e in segments(b):
        inter = np.minimum(e, true[:, 2]) - np.maximum(s, true[:, 1])
        union = np.maximum(e, true[:, 2]) - np.minimum(s, true[:, 1])
        iou = np.where((true[:, 0] == lab) & (inter > 0), inter / union, -1.0)   # -1: other label or disjoint
        j = int(np.argmax(iou))                                # earliest on a tie
        if iou[j] >= k and not hit[j]:
            tp += 1
            hit[j] = True
        else:
            fp += 1
    return tp, fp, int(len(true) - hit.sum())


def _f1(tp, fp, fn):
    """F1 = 2PR/(P+R) = 2tp / (2tp + fp + fn); 0 where tp == 0 (works on arrays)."""
    tp, fp, fn = (np.asarray(v, dtype=np.float64) for v in (tp, fp, fn))
    den = 2 * tp + fp + fn
    return np.divide(2 * tp, den, out=np.zeros_like(tp), where=tp > 0)


def f1_at_k(y_true, y_pred, overlap: float, n_classes: int = N_CLASSES) -> float:
    """Segmental F1@k in [0, 1] from ``f1_at_k_counts`` (0 when there is no true positive)."""
    return float(_f1(*f1_at_k_counts(y_true, y_pred, overlap, n_classes)))


def _per_clip(y_true, y_pred, clips, overlaps, n_classes):
    """Clip ids, per-clip Edit (n,) and per-clip (tp, fp, fn) counts (n, K, 3)."""
    a, b = check_pair(y_true, y_pred, n_classes)
    ks = _overlaps(overlaps)
    ids, groups = clip_groups(clips, len(a))
    edit = np.array([edit_score(a[g], b[g], n_classes) for g in groups])                 # (n,)
    counts = np.array([[f1_at_k_counts(a[g], b[g], k, n_classes) for k in ks] for g in groups],
                      dtype=np.int64).reshape(len(groups), len(ks), 3)                    # (n, K, 3)
    return ids, ks, edit, counts


def segment_scores(y_true, y_pred, clips, overlaps=DEFAULT_OVERLAPS, n_classes: int = N_CLASSES) -> dict:
    """Edit and F1@k per clip and pooled over clips.

    Returns ``{"per_clip": DataFrame(clip, edit, f1@10, f1@25, f1@50), "edit": float,
    "f1@10": float, ...}``: pooled Edit is the mean over clips; pooled F1@k is computed from the
    tp/fp/fn summed over clips (not the mean of per-clip F1). Frames are grouped by clip id in
    their given order; clips are listed in order of first appearance.
    """
    ids, ks, edit, counts = _per_clip(y_true, y_pred, clips, overlaps, n_classes)
    per = pd.DataFrame({"clip": ids, "edit": edit})
    out: dict = {"per_clip": per, "edit": float(edit.mean())}
    for i, k in enumerate(ks):
        key = _f1_key(k)
        per[key] = _f1(counts[:, i, 0], counts[:, i, 1], counts[:, i, 2])
        out[key] = float(_f1(*counts[:, i].sum(axis=0)))
    return out


def segment_ci(y_true, y_pred, clips, n_boot: int = 1000, seed: int = 0, overlaps=DEFAULT_OVERLAPS,
               level: float = 0.95, n_classes: int = N_CLASSES) -> dict[str, tuple[float, float]]:
    """Percentile bootstrap intervals over clips (resampled with replacement) of pooled Edit and
    each pooled F1@k: ``{"edit": (lo, hi), "f1@10": (lo, hi), ...}``.

    Per-clip Edit and tp/fp/fn are computed once; each resample is a weighted sum of them (as
    ``metrics.bootstrap_ci`` does with confusion matrices). (nan, nan) when ``n_boot`` is 0.
    """
    ids, ks, edit, counts = _per_clip(y_true, y_pred, clips, overlaps, n_classes)
    keys = ["edit"] + [_f1_key(k) for k in ks]
    if n_boot <= 0:
        return {key: (float("nan"), float("nan")) for key in keys}
    n = len(ids)
    rng = np.random.default_rng(seed)
    w = np.stack([np.bincount(rng.integers(0, n, n), minlength=n) for _ in range(n_boot)])  # (B, n)
    boot = {"edit": w @ edit / n}                                                             # (B,)
    summed = np.einsum("bn,nkj->bkj", w, counts)                                              # (B, K, 3)
    for i, k in enumerate(ks):
        boot[_f1_key(k)] = _f1(summed[:, i, 0], summed[:, i, 1], summed[:, i, 2])
    q = (1 - level) / 2
    return {key: tuple(float(v) for v in np.quantile(boot[key], [q, 1 - q])) for key in keys}


# --------------------------------------------------------------------------- boundaries and confusions

def boundary_latency(y_true, y_pred, n_classes: int = N_CLASSES) -> np.ndarray:
    """(n_boundaries,) float: for every boundary t of y_true (new class b), s - t for the first
    frame s >= t with y_pred[s] == b, searched up to the end of that true segment; NaN when the
    prediction never reaches b in it. Empty when y_true has no boundary."""
    a, b = check_pair(y_true, y_pred, n_classes)
    starts, ends, _ = runs_of(a)
    out = np.full(len(starts) - 1, np.nan)
    for i, (t, end) in enumerate(zip(starts[1:], ends[1:])):   # every true segment but the first
        hit = np.flatnonzero(b[t:end] == a[t])
        if hit.size:
            out[i] = hit[0]
    return out


def top_confusions(y_true, y_pred, k: int = 2, n_classes: int = N_CLASSES,
                   names=NAMES) -> list[tuple[str, str, float]]:
    """The k largest off-diagonal entries of the row-normalised confusion matrix as
    (true name, predicted name, fraction of that true class's frames), largest first (ties in
    row-major order). Entries of 0 are not confusions and are left out, so fewer than k may come back."""
    if int(k) != k or k < 0:
        raise ValueError(f"k: must be an integer >= 0 (got {k})")
    a, b = check_pair(y_true, y_pred, n_classes)
    m = confusion(a, b, n_classes, normalize=True)
    np.fill_diagonal(m, 0.0)
    flat = m.ravel()
    order = np.argsort(-flat, kind="stable")[:int(k)]
    return [(names[i // n_classes], names[i % n_classes], float(flat[i])) for i in order if flat[i] > 0]
