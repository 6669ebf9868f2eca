"""FSM-constrained temporal decoding of per-frame class posteriors (``FsmDecoder``).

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

The durations and transitions it is fitted from (:func:`segment_lengths`, :func:`min_durations`,
:func:`transition_counts`) are here too; segments are those of :func:`rugbot.segments.segments`.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from rugbot.segments import check_labels, clip_groups, segments
from rugbot.sequences import runs_of
from rugbot.taxonomy import N_CLASSES, TRANSITIONS

_EPS = 1e-12            # emission floor: log(max(p, _EPS))


# --------------------------------------------------------------------------- durations

def _clip_list(labels_by_clip, n_classes: int) -> list[np.ndarray]:
    clips = [check_labels(y, f"labels_by_clip[{i}]", n_classes) for i, y in enumerate(labels_by_clip)]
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
        seg_labels = runs_of(y)[2]                             # the label of each segment, in order
        np.add.at(m, (seg_labels[:-1], seg_labels[1:]), 1)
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
        return self.forward(proba)[0].argmax(axis=1)

    def forward(self, proba, alpha: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The causal forward recursion, resumable: ``(posteriors (T, C), alpha (S,))``, where
        ``posteriors[t]`` = P(class_t | frames so far) and ``alpha`` is the normalised sub-state
        belief after the last frame. Pass that ``alpha`` back to continue with the next frames
        (a stream fed in pieces gives what one call gives); None starts afresh (uniform)."""
        p = self._proba(proba)
        e = np.maximum(p, _EPS)[:, self.state_class]                                # (T, S)
        out = np.empty((len(p), self.n_classes))
        for t in range(len(p)):
            if alpha is None:
                alpha = e[t] / self.n_states                                         # (S,)
            else:
                alpha = (alpha[self._pred] * self._w).sum(axis=1) * e[t]            # predict, then update
            alpha = alpha / alpha.sum()
            out[t] = np.add.reduceat(alpha, self.first)                             # (C,) class posterior
        return out, alpha


def decode_clips(decoder: FsmDecoder, proba, clips, causal: bool = False) -> np.ndarray:
    """(n,) int64: ``decoder.decode`` (or ``filter`` when ``causal``) applied to each clip's frames
    (grouped by clip id, in their given order), aligned with the input rows of ``proba`` (n, C)."""
    p = np.asarray(proba)
    if p.ndim != 2:
        raise ValueError(f"proba: expected shape (n, {decoder.n_classes}), got {p.shape}")
    _, groups = clip_groups(clips, len(p))
    run = decoder.filter if causal else decoder.decode
    out = np.empty(len(p), dtype=np.int64)
    for g in groups:
        out[g] = run(p[g])
    return out
