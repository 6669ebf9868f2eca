"""Segment-level evaluation and FSM-constrained temporal decoding of per-frame predictions.

Everything here is plain numpy, written from the definitions below. Labels are 1-d integer
arrays of class ids 0..C-1 (``rugbot.taxonomy``); a *segment* is a maximal run of equal labels,
``(label, start, end)`` with ``end`` exclusive.

Segment metrics (frame-wise macro-F1 is in ``rugbot.metrics``)
---------------------------------------------------------------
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
* **Inter-rater agreement**: Cohen's kappa (Cohen, 1960), (p_o - p_e) / (1 - p_e) from the
  confusion matrix of two annotators' frame labels; and boundary offsets, the signed distance
  from each boundary of annotator a to the nearest boundary of annotator b with the same
  (from, to) pair.

Decoding (``FsmDecoder``)
-------------------------
An explicit-duration HMM built by state chains (Rabiner, "A tutorial on hidden Markov models",
Proc. IEEE 1989, §IV-D; Yu, "Hidden semi-Markov models", Artificial Intelligence 2010): class c
is expanded into ``min_dur[c]`` chained sub-states; sub-state i goes to i+1 with probability 1,
and the last one either stays (self-loop) or leaves to the first sub-state of a class that the
FSM of Figure 3 allows (``taxonomy.TRANSITIONS``). The frames beyond the minimum are then
geometric: with mean complete-segment length L_c, ``p_leave[c] = 1 / max(L_c - min_dur[c] + 1, 1)``.
The leave mass is split between the allowed successors in proportion to how often the
training labels take each transition (add-one smoothing). A clip may start anywhere (uniform
initial distribution over all sub-states). Emissions are the classifier's per-frame class
posteriors, ``log(max(p, 1e-12))``, shared by every sub-state of the class: our models are
trained with class-balanced weights, so their posteriors stand in for scaled likelihoods
p(x | c) / p(x) (the hybrid HMM/ANN argument of Bourlard & Morgan, 1994). ``decode`` is Viterbi
(offline); ``filter`` is the causal forward filter (the output at t uses frames 0..t only).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import pandas as pd

from rugbot.metrics import confusion
from rugbot.taxonomy import N_CLASSES, NAMES, TRANSITIONS

DEFAULT_OVERLAPS = (0.10, 0.25, 0.50)
_EPS = 1e-12            # emission floor: log(max(p, _EPS))


# --------------------------------------------------------------------------- input checks

def _labels(x, name: str, n_classes: int | None = N_CLASSES) -> np.ndarray:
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


def _pair(y_true, y_pred, n_classes: int | None = N_CLASSES, names=("y_true", "y_pred")):
    """Two checked label arrays of equal length."""
    a = _labels(y_true, names[0], n_classes)
    b = _labels(y_pred, names[1], n_classes)
    if len(a) != len(b):
        raise ValueError(f"{names[1]}: length {len(b)} does not match {names[0]} (length {len(a)})")
    return a, b


def _clip_groups(clips, n: int) -> tuple[np.ndarray, list[np.ndarray]]:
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
    y = _labels(labels, "labels", n_classes=None)
    cuts = np.concatenate([[0], np.flatnonzero(y[1:] != y[:-1]) + 1, [len(y)]])   # (n_segs + 1,)
    return [(int(y[s]), int(s), int(e)) for s, e in zip(cuts[:-1], cuts[1:])]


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
    a, b = _pair(y_true, y_pred, n_classes)
    st = [s[0] for s in segments(a)]
    sp = [s[0] for s in segments(b)]
    return 1.0 - _levenshtein(sp, st) / max(len(sp), len(st))


def f1_at_k_counts(y_true, y_pred, overlap: float, n_classes: int = N_CLASSES) -> tuple[int, int, int]:
    """(tp, fp, fn) of segmental F1@k at IoU threshold ``overlap`` (MS-TCN's matching: each
    predicted segment, in order, pairs with its best-IoU same-label true segment; TP when the IoU
    is >= overlap and that true segment is still unmatched, FP otherwise; FN = unmatched true
    segments)."""
    (k,) = _overlaps([overlap])
    a, b = _pair(y_true, y_pred, n_classes)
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
    a, b = _pair(y_true, y_pred, n_classes)
    ks = _overlaps(overlaps)
    ids, groups = _clip_groups(clips, len(a))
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


# --------------------------------------------------------------------------- durations

def _clip_list(labels_by_clip, n_classes: int) -> list[np.ndarray]:
    clips = [_labels(y, f"labels_by_clip[{i}]", n_classes) for i, y in enumerate(labels_by_clip)]
    if not clips:
        raise ValueError("labels_by_clip: no clips given")
    return clips


def segment_lengths(labels_by_clip: Iterable, n_classes: int = N_CLASSES,
                    drop_edges: bool = True) -> dict[int, np.ndarray]:
    """{class: (n_segments,) int64 lengths in frames of that class's segments}, every class a key.

    With ``drop_edges`` the first and last segment of every clip are left out: the clip's start
    and end cut them, so their length is only a lower bound.
    """
    out: dict[int, list[int]] = {c: [] for c in range(n_classes)}
    for y in _clip_list(labels_by_clip, n_classes):
        segs = segments(y)
        if drop_edges:
            segs = segs[1:-1]
        for lab, s, e in segs:
            out[lab].append(e - s)
    return {c: np.asarray(v, dtype=np.int64) for c, v in out.items()}


def min_durations(lengths: Mapping[int, np.ndarray], quantile: float = 0.05, floor: int = 1,
                  n_classes: int | None = None) -> np.ndarray:
    """(n_classes,) int minimum durations: the ``quantile`` of each class's segment lengths
    (``numpy.quantile(method="lower")``, so an observed length), at least ``floor``; a class with
    no segment gets ``floor``. ``n_classes`` defaults to the largest key + 1.

    A low quantile rather than the minimum: annotator jitter (a boundary placed a few frames off,
    a slip of the mouse) makes a few segments very short, and the minimum would follow them and
    let the decoder keep one-frame flickers; the 5% quantile is robust to those few.
    """
    if not 0 <= quantile <= 1:
        raise ValueError(f"quantile: {quantile} is not in [0, 1]")
    if int(floor) != floor or floor < 1:
        raise ValueError(f"floor: must be an integer >= 1 (got {floor})")
    if n_classes is None:
        if not lengths:
            raise ValueError("lengths: empty mapping (and no n_classes given)")
        n_classes = max(int(c) for c in lengths) + 1
    out = np.full(n_classes, int(floor), dtype=np.int64)
    for c, v in lengths.items():
        v = np.asarray(v)
        if not 0 <= int(c) < n_classes:
            raise ValueError(f"lengths: class {c} is outside 0..{n_classes - 1}")
        if v.size:
            if np.any(v < 1):
                raise ValueError(f"lengths: class {c} has a segment length below 1")
            out[int(c)] = max(int(floor), int(np.quantile(v, quantile, method="lower")))
    return out


def transition_counts(labels_by_clip: Iterable, n_classes: int = N_CLASSES) -> np.ndarray:
    """(C, C) int64: how often a segment of class a is followed by one of class b (a != b), over
    every boundary of every clip."""
    m = np.zeros((n_classes, n_classes), dtype=np.int64)
    for y in _clip_list(labels_by_clip, n_classes):
        change = np.flatnonzero(y[1:] != y[:-1])
        np.add.at(m, (y[change], y[change + 1]), 1)
    return m


# --------------------------------------------------------------------------- the decoder

class FsmDecoder:
    """Explicit-duration (state-chain) HMM over the knot FSM; see the module docstring.

    ``min_dur`` (C,) int >= 1 and ``mean_len`` (C,) mean complete-segment lengths in frames;
    ``successor_counts`` (C, C) training transition counts (entries for transitions the FSM
    forbids are ignored; None = all zero, i.e. successors equally likely); ``transitions`` maps
    each class to its allowed successors (self-loops need not be listed). A class with no
    successor never leaves (p_leave = 0).

    Attributes: ``p_leave`` (C,), ``exit_prob`` (C, C) = P(next class = b | leaving a) (rows of
    classes with successors sum to 1), ``state_class`` (S,), ``first`` / ``last`` (C,) sub-state
    indices, ``n_states`` S = sum(min_dur).
    """

    def __init__(self, min_dur, mean_len, successor_counts=None, transitions=TRANSITIONS,
                 n_classes: int = N_CLASSES):
        C = int(n_classes)
        md = np.asarray(min_dur)
        if md.shape != (C,) or not np.issubdtype(md.dtype, np.number) or np.any(md != np.round(md)) or np.any(md < 1):
            raise ValueError(f"min_dur: expected ({C},) integers >= 1, got {md!r}")
        ml = np.asarray(mean_len, dtype=np.float64)
        if ml.shape != (C,) or not np.all(np.isfinite(ml)) or np.any(ml <= 0):
            raise ValueError(f"mean_len: expected ({C},) finite lengths > 0, got {ml!r}")
        sc = np.zeros((C, C)) if successor_counts is None else np.asarray(successor_counts, dtype=np.float64)
        if sc.shape != (C, C) or not np.all(np.isfinite(sc)) or np.any(sc < 0):
            raise ValueError(f"successor_counts: expected a ({C}, {C}) array of counts >= 0, got shape {sc.shape}")
        allowed = np.zeros((C, C), dtype=bool)                 # allowed[a, b]: a -> b, a != b
        for a, nexts in transitions.items():
            if not 0 <= int(a) < C:
                raise ValueError(f"transitions: class {a} is outside 0..{C - 1}")
            for b in nexts:
                if not 0 <= int(b) < C:
                    raise ValueError(f"transitions: successor {b} of {a} is outside 0..{C - 1}")
                if int(b) != int(a):
                    allowed[int(a), int(b)] = True
        self.n_classes = C
        self.min_dur = md.astype(np.int64)
        self.mean_len = ml
        self.allowed = allowed
        has_exit = allowed.any(axis=1)
        # Geometric extra duration beyond min_dur with mean L - min_dur: p = 1 / (L - min_dur + 1).
        self.p_leave = np.where(has_exit, 1.0 / np.maximum(ml - self.min_dur + 1, 1.0), 0.0)        # (C,)
        w = np.where(allowed, sc + 1.0, 0.0)                   # add-one smoothing over allowed successors
        self.exit_prob = np.divide(w, w.sum(axis=1, keepdims=True), out=np.zeros_like(w),
                                   where=w.sum(axis=1, keepdims=True) > 0)                         # (C, C)
        self._build()

    @classmethod
    def fit(cls, labels_by_clip: Iterable, quantile: float = 0.05, transitions=TRANSITIONS,
            n_classes: int = N_CLASSES) -> FsmDecoder:
        """Durations and transition counts from training label sequences (one 1-d array per clip).

        min_dur: ``min_durations`` of the complete (non-edge) segments at ``quantile``; a class
        with no complete segment (RESET, which always ends a clip) takes them from its edge
        segments instead -- lower bounds of its true lengths, so its minimum stays on the safe side
        -- rather than the floor of 1 frame. mean_len: mean complete-segment length; for a class
        with no complete segment, the mean of its edge segments, or min_dur when it never occurs.
        successor_counts: every boundary.
        """
        clips = _clip_list(labels_by_clip, n_classes)
        full = segment_lengths(clips, n_classes, drop_edges=True)
        edges = segment_lengths(clips, n_classes, drop_edges=False)
        md = min_durations({c: full[c] if full[c].size else edges[c] for c in range(n_classes)}, quantile,
                           n_classes=n_classes)
        ml = np.array([full[c].mean() if full[c].size else edges[c].mean() if edges[c].size else md[c]
                       for c in range(n_classes)], dtype=np.float64)
        return cls(md, ml, transition_counts(clips, n_classes), transitions, n_classes)

    def _build(self):
        """Expanded states and, for each sub-state, its predecessors and their log-probabilities:
        ``_pred`` (S, K) indices and ``_logw`` (S, K) (``-inf`` pads), K the largest in-degree."""
        C, md = self.n_classes, self.min_dur
        self.first = np.concatenate([[0], np.cumsum(md)[:-1]]).astype(np.int64)    # (C,)
        self.last = self.first + md - 1                                             # (C,)
        S = int(md.sum())
        self.n_states = S
        self.state_class = np.repeat(np.arange(C), md)                              # (S,)
        with np.errstate(divide="ignore"):
            log_stay = np.log1p(-self.p_leave)                                      # (C,), -inf when p_leave = 1
            log_exit = np.log(self.p_leave[:, None] * self.exit_prob)               # (C, C), -inf where forbidden
        preds: list[list[tuple[int, float]]] = [[] for _ in range(S)]
        for c in range(C):
            for i in range(self.first[c] + 1, self.last[c] + 1):
                preds[i].append((i - 1, 0.0))                  # chain: probability 1
            preds[self.last[c]].append((int(self.last[c]), float(log_stay[c])))     # self-loop
            for a in np.flatnonzero(self.allowed[:, c]):
                preds[self.first[c]].append((int(self.last[a]), float(log_exit[a, c])))
        K = max(len(p) for p in preds)
        self._pred = np.zeros((S, K), dtype=np.int64)
        self._logw = np.full((S, K), -np.inf)
        for s, p in enumerate(preds):
            for j, (i, lw) in enumerate(p):
                self._pred[s, j], self._logw[s, j] = i, lw
        self._w = np.exp(self._logw)                                                # (S, K), 0 pads
        self._log_init = -np.log(S)

    def _proba(self, proba) -> np.ndarray:
        """A checked (T, C) float64 probability array."""
        p = np.asarray(proba)
        if p.ndim != 2 or p.shape[1] != self.n_classes:
            raise ValueError(f"proba: expected shape (T, {self.n_classes}), got {p.shape}")
        if p.shape[0] == 0:
            raise ValueError("proba: empty (no frames)")
        if not np.issubdtype(p.dtype, np.number) or p.dtype == bool:
            raise ValueError(f"proba: expected numbers, got dtype {p.dtype}")
        p = p.astype(np.float64)
        if not np.all(np.isfinite(p)):
            raise ValueError("proba: contains NaN or infinite values")
        if p.min() < 0 or p.max() > 1 + 1e-6:
            raise ValueError(f"proba: values must be probabilities in [0, 1] (got {p.min():g}..{p.max():g})")
        return p

    def decode(self, proba) -> np.ndarray:
        """(T,) int64 Viterbi class sequence for per-frame class probabilities ``proba`` (T, C).

        Never a transition the FSM forbids; every interior segment lasts >= min_dur of its class
        (the first and last may be shorter: a clip can start or end mid-segment).
        """
        p = self._proba(proba)
        T = len(p)
        loge = np.log(np.maximum(p, _EPS))[:, self.state_class]                    # (T, S)
        rows = np.arange(self.n_states)
        back = np.empty((T, self.n_states), dtype=np.int64)                        # best predecessor
        delta = self._log_init + loge[0]                                            # (S,)
        for t in range(1, T):
            cand = delta[self._pred] + self._logw                                   # (S, K)
            j = cand.argmax(axis=1)
            back[t] = self._pred[rows, j]
            delta = cand[rows, j] + loge[t]
        path = np.empty(T, dtype=np.int64)
        path[-1] = int(delta.argmax())
        for t in range(T - 1, 0, -1):
            path[t - 1] = back[t, path[t]]
        return self.state_class[path]

    def filter(self, proba) -> np.ndarray:
        """(T,) int64 causal decoding: at each t, the class with the largest filtered posterior
        P(class_t | frames 0..t) (normalised forward recursion, summed over the class's sub-states).
        ``output[t]`` depends on ``proba[:t+1]`` only. Being per-frame argmaxes, consecutive outputs
        may form transitions the FSM forbids, unlike ``decode``."""
        p = self._proba(proba)
        e = np.maximum(p, _EPS)[:, self.state_class]                                # (T, S)
        out = np.empty(len(p), dtype=np.int64)
        alpha = e[0] / self.n_states                                                 # (S,)
        for t in range(len(p)):
            if t:
                alpha = (alpha[self._pred] * self._w).sum(axis=1) * e[t]            # predict, then update
            alpha = alpha / alpha.sum()
            out[t] = int(np.add.reduceat(alpha, self.first).argmax())              # (C,) class posterior
        return out


def decode_clips(decoder: FsmDecoder, proba, clips, causal: bool = False) -> np.ndarray:
    """(n,) int64: ``decoder.decode`` (or ``filter`` when ``causal``) applied to each clip's frames
    (grouped by clip id, in their given order), aligned with the input rows of ``proba`` (n, C)."""
    p = np.asarray(proba)
    if p.ndim != 2:
        raise ValueError(f"proba: expected shape (n, {decoder.n_classes}), got {p.shape}")
    _, groups = _clip_groups(clips, len(p))
    run = decoder.filter if causal else decoder.decode
    out = np.empty(len(p), dtype=np.int64)
    for g in groups:
        out[g] = run(p[g])
    return out


# --------------------------------------------------------------------------- boundaries and agreement

def _boundaries(y: np.ndarray) -> np.ndarray:
    """(n_b,) frames t >= 1 where y[t] != y[t-1]."""
    return np.flatnonzero(y[1:] != y[:-1]) + 1


def boundary_latency(y_true, y_pred, n_classes: int = N_CLASSES) -> np.ndarray:
    """(n_boundaries,) float: for every boundary t of y_true (new class b), s - t for the first
    frame s >= t with y_pred[s] == b, searched up to the end of that true segment; NaN when the
    prediction never reaches b in it. Empty when y_true has no boundary."""
    a, b = _pair(y_true, y_pred, n_classes)
    cuts = np.append(_boundaries(a), len(a))
    out = np.full(len(cuts) - 1, np.nan)
    for i, (t, end) in enumerate(zip(cuts[:-1], cuts[1:])):
        hit = np.flatnonzero(b[t:end] == a[t])
        if hit.size:
            out[i] = hit[0]
    return out


def cohen_kappa(a, b, n_classes: int = N_CLASSES) -> float:
    """Cohen's kappa of two annotators' frame labels: (p_o - p_e) / (1 - p_e), p_o the observed
    agreement (trace of the confusion matrix / n), p_e the agreement expected from the two label
    marginals. NaN when p_e = 1 (both used one and the same class only: undefined, as scikit-learn)."""
    x, y = _pair(a, b, n_classes, names=("a", "b"))
    m = confusion(x, y, n_classes).astype(np.float64)
    n = m.sum()
    po = np.trace(m) / n
    pe = float(m.sum(axis=1) @ m.sum(axis=0)) / n ** 2
    return float("nan") if pe >= 1 else float((po - pe) / (1 - pe))


def boundary_offsets(a, b, n_classes: int = N_CLASSES) -> np.ndarray:
    """(n_boundaries of a,) float: for each boundary of annotator a (frame t_a, transition
    from -> to), t_b - t_a for the nearest boundary t_b of annotator b with the same (from, to)
    pair (the earlier one on a tie); NaN if b has no such boundary in the clip."""
    x, y = _pair(a, b, n_classes, names=("a", "b"))
    ta, tb = _boundaries(x), _boundaries(y)
    out = np.full(len(ta), np.nan)
    for i, t in enumerate(ta):
        same = tb[(y[tb - 1] == x[t - 1]) & (y[tb] == x[t])]
        if same.size:
            d = same - t
            out[i] = d[np.argmin(np.abs(d))]                   # tb sorted: argmin takes the earlier on a tie
    return out


def top_confusions(y_true, y_pred, k: int = 2, n_classes: int = N_CLASSES,
                   names=NAMES) -> list[tuple[str, str, float]]:
    """The k largest off-diagonal entries of the row-normalised confusion matrix as
    (true name, predicted name, fraction of that true class's frames), largest first (ties in
    row-major order). Entries of 0 are not confusions and are left out, so fewer than k may come back."""
    if int(k) != k or k < 0:
        raise ValueError(f"k: must be an integer >= 0 (got {k})")
    a, b = _pair(y_true, y_pred, n_classes)
    m = confusion(a, b, n_classes, normalize=True)
    np.fill_diagonal(m, 0.0)
    flat = m.ravel()
    order = np.argsort(-flat, kind="stable")[:int(k)]
    return [(names[i // n_classes], names[i % n_classes], float(flat[i])) for i in order if flat[i] > 0]
