"""Why ours differs from the paper: diagnostics the report's "why" column quotes (notebook 10).

Each function measures one thing on the frame table and returns a table; none of them trains a
network but :func:`lstm_candidates`, whose runs go through the run store. Classifiers here are
gradient-boosted trees cross-validated with folds grouped by clip (:mod:`rugbot.grouped_cv`), so
a score says what the features tell in clips the trees have not seen: an upper bound of what a
model can learn from those features, not a model of the paper's.

* :func:`pair_separability` -- how far one frame or one window of the real-available features
  (x, y, vx, vy, engaged) tells each pair of classes apart on the real clips: balanced accuracy
  and ROC AUC, with a 95% interval over clips. The loops first, then GRASP/RESET and PULL/BEAT.
* :func:`position_information` -- per class (one against the rest), how much the hook's absolute
  position tells, against its position relative to the pair being knotted.
* :func:`seven_class_bound` -- all seven classes at once from the real-available features, trained
  on the real train clips and scored on the real test clips, as the models are.
* :func:`channel_information` -- per domain, what each group of channels tells about the class:
  the sim-only channels (orientation, gripper, arm joints) in simulation, the hook's channels in
  both domains.
* :func:`zero_columns` -- the share of real test rows in which an ablation leaves only zeros.
* :func:`lstm_candidates` -- the paper's LSTM as stated, and variants of it that the paper's text
  leaves open (the last hidden state instead of the mean, no input LayerNorm), trained alike, beside
  the Transformer trained on the same windows.
"""
from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from rugbot import metrics
from rugbot.features import ABLATIONS, FEATURE_NAMES, GROUPS, REAL_ZERO_MASK, SIM_ONLY_MASK, ablation_mask
from rugbot.grouped_cv import out_of_fold
from rugbot.sequences import runs_of
from rugbot.taxonomy import NAMES, SubAction
from rugbot.windows import episode_keys, window_index

SHARED = ("hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged")   # what real clips carry (Table 1)
# the pairs the paper and ours disagree on first: the loops, then the two ends of the cycle, then PULL/BEAT
NAMED_PAIRS = (("LOOP_R", "LOOP_L"), ("GRASP", "RESET"), ("PULL", "BEAT"))


def _rows(ft: pd.DataFrame, domain: str = "real", split: str | None = None) -> np.ndarray:
    m = ft["domain"].to_numpy() == domain
    if split is not None:
        m &= ft["split"].to_numpy() == split
    return np.flatnonzero(m)


class Frames:
    """The frame table's ``columns`` and its window indices, each computed once, whatever the number
    of windows drawn from them (a paper-scale table has 295K rows)."""

    def __init__(self, ft: pd.DataFrame, columns=SHARED):
        self.columns = tuple(columns)
        self.feats = ft[list(self.columns)].to_numpy(dtype=np.float32)
        self.keys = episode_keys(ft)
        self._index: dict[int, np.ndarray] = {}

    def windows(self, rows: np.ndarray, width: int = 11, relative: bool = False) -> np.ndarray:
        """(len(rows), width * len(columns)) flattened, edge-padded windows centred on ``rows``;
        ``relative``: the hook's x and y as offsets from the centre frame's (where the hook is, gone;
        how it moves, kept)."""
        if width not in self._index:
            self._index[width] = window_index(self.keys, width)
        X = self.feats[self._index[width][rows]]                      # (n, W, C)
        if relative:
            for c, name in enumerate(self.columns):
                if name in ("hook_x", "hook_y"):
                    X[:, :, c] -= X[:, width // 2, c][:, None]
        return X.reshape(len(rows), -1)


def _balanced_accuracy(y: np.ndarray, pred: np.ndarray) -> float:
    return float(metrics.balanced_accuracy_from_confusion(metrics.confusion(y, pred, 2)))


def _auc_interval(y, score, groups, n_boot: int, seed: int) -> tuple[float, float]:
    """95% interval of the ROC AUC when clips are resampled with replacement (a ranking statistic,
    so not the confusion-matrix bootstrap of :func:`rugbot.metrics.bootstrap_ci`)."""
    if not n_boot:
        return np.nan, np.nan
    rng = np.random.default_rng(seed)
    ug, inv = np.unique(groups, return_inverse=True)
    members = [np.flatnonzero(inv == g) for g in range(len(ug))]
    vals = []
    for _ in range(n_boot):
        rows = np.concatenate([members[g] for g in rng.integers(0, len(ug), len(ug))])
        if len(np.unique(y[rows])) == len(np.unique(y)):
            vals.append(_auc(y[rows], score[rows]))
    lo, hi = np.percentile(vals, [2.5, 97.5]) if vals else (np.nan, np.nan)
    return float(lo), float(hi)


def _auc(y, score) -> float:
    from sklearn.metrics import roc_auc_score
    return float(roc_auc_score(y, score))


def _binary_rows(label: np.ndarray, rows: np.ndarray, a: int, b: int, per_class: int, seed: int) -> np.ndarray:
    """Up to ``per_class`` rows of each of classes a and b among ``rows`` (evenly drawn, sorted)."""
    rng = np.random.default_rng(seed)
    take = []
    for c in (a, b):
        r = rows[label[rows] == c]
        take.append(np.sort(rng.choice(r, per_class, replace=False)) if len(r) > per_class else r)
    return np.concatenate(take)


def pair_separability(ft: pd.DataFrame, width: int = 11, pairs=None, folds: int = 5, n_boot: int = 200,
                      seed: int = 0, max_iter: int = 200, per_class: int = 4000, workers: int = 1,
                      columns=SHARED) -> pd.DataFrame:
    """``pair, features, windows, balanced accuracy (+ interval), AUC``: every pair of classes (the
    named ones first) on the real clips, from single frames and from ``width``-frame windows of
    ``columns`` (the real-available features); the named pairs also from windows whose positions
    are relative to their centre frame."""
    label = ft["label"].to_numpy()
    groups = ft["episode"].astype(str).to_numpy()
    real = _rows(ft, "real")
    frames = Frames(ft, columns)
    order = [tuple(SubAction[n] for n in p) for p in NAMED_PAIRS]
    order += [p for p in itertools.combinations(range(len(NAMES)), 2) if p not in order and p[::-1] not in order]
    pairs = order if pairs is None else [tuple(SubAction[n] if isinstance(n, str) else n for n in p) for p in pairs]
    sets = [("single frames", 1, False), (f"{width}-frame windows", width, False)]
    jobs, meta = [], []
    present = set(np.unique(label[real]).tolist())
    absent = [(a, b) for a, b in pairs if a not in present or b not in present]   # e.g. recorded clips without ADVANCE
    for a, b in [q for q in pairs if q not in absent]:
        rows = _binary_rows(label, real, a, b, per_class, seed)
        y = (label[rows] == b).astype(np.int64)
        named = (NAMES[a], NAMES[b]) in NAMED_PAIRS
        for name, w, rel in sets + ([(f"{width}-frame windows, positions relative to the centre frame", width, True)]
                                    if named else []):
            jobs.append((frames.windows(rows, w, rel), y, groups[rows], folds, seed, max_iter, "pair separability"))
            meta.append((f"{NAMES[a]} / {NAMES[b]}", name, rows))
    probs = out_of_fold(jobs, workers)
    out = []
    for (pair, name, rows), (X, y, g, *_), p in zip(meta, jobs, probs):
        pred = (p[:, 1] > 0.5).astype(np.int64)
        lo, hi = metrics.bootstrap_ci(y, pred, g, n_boot, seed, n_classes=2, stat=metrics.balanced_accuracy_from_confusion)
        out.append({"pair": pair, "features": name, "windows": len(y), "balanced accuracy": _balanced_accuracy(y, pred),
                    "ci_low": lo, "ci_high": hi, "auc": _auc(y, p[:, 1])})
    out += [{"pair": f"{NAMES[a]} / {NAMES[b]}", "features": "not measured: a class has no real frames", "windows": 0,
             "balanced accuracy": np.nan, "ci_low": np.nan, "ci_high": np.nan, "auc": np.nan} for a, b in absent]
    return pd.DataFrame(out)


def active_pair_x(ft: pd.DataFrame) -> np.ndarray:
    """Per row, the x of the warp pair being knotted, estimated from the data: the median hook x
    over the loop frames of the knot cycle the row belongs to (a cycle runs from one GRASP to the
    next; a loop wraps the pair's threads, so its median x is the pair's). NaN in a cycle without
    loop frames. Reads the labels: a diagnostic's upper bound, not a feature a model could use."""
    keys = episode_keys(ft)
    label = ft["label"].to_numpy()
    x = ft["hook_x"].to_numpy(dtype=np.float64)
    starts, _, vals = runs_of(label, keys)
    grasp = np.zeros(len(ft), dtype=np.int64)
    grasp[starts[vals == SubAction.GRASP]] = 1
    new_rec = np.r_[True, keys[1:] != keys[:-1]]
    cycle = np.cumsum(grasp | new_rec)                       # a cycle id, new at every GRASP and recording
    loops = np.isin(label, [SubAction.LOOP_R, SubAction.LOOP_L])
    med = pd.Series(np.where(loops, x, np.nan)).groupby(cycle).transform("median").to_numpy()
    return med


def position_information(ft: pd.DataFrame, folds: int = 5, n_boot: int = 200, seed: int = 0, max_iter: int = 200,
                         workers: int = 1) -> pd.DataFrame:
    """``class, features, AUC (+ interval)``: per class against the rest, on single real frames,
    from the hook's absolute position (x, y) and from its position relative to the pair being
    knotted (x - pair x, y; :func:`active_pair_x`)."""
    real = _rows(ft, "real")
    pair = active_pair_x(ft)[real]
    keep = ~np.isnan(pair)
    real, pair = real[keep], pair[keep]
    xy = ft[["hook_x", "hook_y"]].to_numpy(dtype=np.float64)[real]
    rel = np.column_stack([xy[:, 0] - pair, xy[:, 1]])
    label = ft["label"].to_numpy()[real]
    groups = ft["episode"].astype(str).to_numpy()[real]
    jobs, meta = [], []
    for c in np.unique(label):                              # the classes the real frames hold
        y = (label == c).astype(np.int64)
        for name, X in (("absolute (x, y)", xy), ("relative to the active pair (x - pair x, y)", rel)):
            jobs.append((X, y, groups, folds, seed, max_iter, "position information"))
            meta.append((NAMES[c], name))
    out = []
    for (cls, name), (X, y, g, *_), p in zip(meta, jobs, out_of_fold(jobs, workers)):
        lo, hi = _auc_interval(y, p[:, 1], g, n_boot, seed)
        out.append({"class": cls, "features": name, "frames": len(y), "auc": _auc(y, p[:, 1]), "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(out)


def seven_class_bound(ft: pd.DataFrame, width: int = 11, n_boot: int = 1000, seed: int = 0,
                      max_iter: int = 200) -> pd.DataFrame:
    """``features, test macro-F1 (+ interval over test clips)``: gradient-boosted trees on the
    real-available features of the real train clips, scored on the real test clips -- what those
    features tell about all seven classes, from single frames and from windows."""
    from rugbot.grouped_cv import fold_proba

    label = ft["label"].to_numpy()
    clips = ft["episode"].astype(str).to_numpy()
    tr, te = _rows(ft, "real", "train"), _rows(ft, "real", "test")
    rows = np.concatenate([tr, te])
    frames = Frames(ft)
    out = []
    for name, w, rel in (("single frames", 1, False), (f"{width}-frame windows", width, False),
                         (f"{width}-frame windows, positions relative to the centre frame", width, True)):
        X = frames.windows(rows, w, rel)
        y = label[rows]
        p = fold_proba(X, y, np.arange(len(tr)), np.arange(len(tr), len(rows)), seed, max_iter)
        pred = np.unique(y)[p.argmax(1)]
        lo, hi = metrics.bootstrap_ci(label[te], pred, clips[te], n_boot, seed)
        out.append({"features": name, "train frames": len(tr), "test frames": len(te),
                    "test macro-F1": metrics.macro_f1(label[te], pred), "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(out)


CHANNELS = {
    "sim-only (orientation, arm joints)": [n for n, s in zip(FEATURE_NAMES, SIM_ONLY_MASK) if s],
    "gripper": [n for n, z, s in zip(FEATURE_NAMES, REAL_ZERO_MASK, SIM_ONLY_MASK) if z and not s],
    "hook position (x, y)": ["hook_x", "hook_y"],
    "hook velocity (vx, vy)": ["hook_vx", "hook_vy"],
    "all real-available (x, y, vx, vy, engaged)": list(SHARED),
}


def channel_information(ft: pd.DataFrame, folds: int = 5, per_domain: int = 20_000, seed: int = 0,
                        max_iter: int = 200, workers: int = 1) -> pd.DataFrame:
    """``domain, channels, macro-F1``: all seven classes from single frames of one channel group,
    cross-validated with folds grouped by episode or clip, in each domain (a channel that is zero
    in every real row is reported as such, not fitted)."""
    rng = np.random.default_rng(seed)
    label = ft["label"].to_numpy()
    groups = episode_keys(ft)
    jobs, meta = [], []
    for dom in ("sim", "real"):
        rows = _rows(ft, dom)
        if len(rows) > per_domain:
            rows = np.sort(rng.choice(rows, per_domain, replace=False))
        for name, cols in CHANNELS.items():
            X = ft[cols].to_numpy(dtype=np.float32)[rows]
            if not np.any(X):
                meta.append((dom, name, len(rows), None))
                continue
            jobs.append((X, label[rows], groups[rows], folds, seed, max_iter, "channel information"))
            meta.append((dom, name, len(rows), len(jobs) - 1))
    probs = out_of_fold(jobs, workers)
    out = []
    for dom, name, n, j in meta:
        if j is None:
            out.append({"domain": dom, "channels": name, "frames": n, "macro-F1": np.nan, "note": "zero in every row"})
            continue
        y = jobs[j][1]
        out.append({"domain": dom, "channels": name, "frames": n,
                    "macro-F1": metrics.macro_f1(y, np.unique(y)[probs[j].argmax(1)]), "note": ""})
    return pd.DataFrame(out)


def zero_columns(ft: pd.DataFrame, ablations=None) -> pd.DataFrame:
    """``ablation, columns left, share of real test rows that are all zero``: what a model trained
    with that ablation can still see of a real test frame."""
    te = _rows(ft, "real", "test")
    X = ft[list(FEATURE_NAMES)].to_numpy(dtype=np.float32)[te]
    out = []
    for name in ablations or ABLATIONS:
        keep = ablation_mask(name).astype(bool)
        out.append({"ablation": name, "groups left": ", ".join(g for g in GROUPS if g not in ABLATIONS[name]),
                    "real test rows all zero": float(np.mean(~np.any(X[:, keep] != 0, axis=1)))})
    return pd.DataFrame(out)


# what the paper's LSTM description (§2.4: "two-layer LSTM, 192 hidden units, input LayerNorm,
# mean-pooled hidden states") leaves open, each a variant of rugbot.models.lstm.LSTMNet
LSTM_CANDIDATES = {
    "as stated (mean of the hidden states, input LayerNorm)": {},
    "last hidden state instead of the mean": {"pool": "last"},
    "no input LayerNorm": {"input_norm": False},
}


def lstm_specs(params, frame_table: pd.DataFrame, max_train_windows: int) -> tuple[dict[str, object], object]:
    """The mixed LSTM's run spec (first seed) at ``max_train_windows`` training windows, once per
    candidate of :data:`LSTM_CANDIDATES`, and the mixed Transformer's at the same windows (the
    paper's collapse is relative to the Transformer)."""
    import dataclasses

    from rugbot import runs
    n_train = int(runs.regime_rows(frame_table, "mixed")["train"].sum())
    cap = min(max_train_windows, params.train.max_train_windows or n_train)
    p = params if cap >= n_train else params.model_copy(
        update={"train": params.train.model_copy(update={"max_train_windows": cap})})    # all windows: the grid's own run
    base = runs.make_spec(p, frame_table, "lstm", "mixed")
    lstms = {name: dataclasses.replace(base, hyper={**base.hyper, **extra}) for name, extra in LSTM_CANDIDATES.items()}
    return lstms, runs.make_spec(p, frame_table, "transformer", "mixed")


def lstm_candidates(results: dict, transformer, n_boot: int = 1000) -> pd.DataFrame:
    """``model, train windows, test macro-F1 (+ interval), collapses?``: the LSTM runs of
    :func:`lstm_specs` and the Transformer trained on the same windows; "collapses" is the
    paper's criterion, F1 below half that Transformer's."""
    out = []
    for name, r in [*results.items(), ("Transformer, the same windows (the reference)", transformer)]:
        lo, hi = r.ci(n_boot) if n_boot else (np.nan, np.nan)
        out.append({"candidate": name, "train windows": r.train_windows, "test macro-F1": r.macro_f1,
                    "ci_low": lo, "ci_high": hi,
                    "collapses": "" if r is transformer else bool(r.macro_f1 < 0.5 * transformer.macro_f1)})
    return pd.DataFrame(out)
