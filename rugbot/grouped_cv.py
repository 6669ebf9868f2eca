"""Out-of-fold predictions of gradient-boosted trees, with folds grouped by recording.

A window never shares a fold with its own recording (episode or clip), so a score says how well
the features tell the classes apart in recordings the trees have not seen. Used by the domain
classifier (:mod:`rugbot.domain`) and the diagnostics of why ours differs (:mod:`rugbot.diagnostics`).
"""
from __future__ import annotations

import numpy as np

from rugbot.errors import RugbotError


class TooFewRecordings(RugbotError, ValueError):
    """Fewer recordings (or classes) than a grouped cross-validation needs; one line naming both."""


def fold_proba(X: np.ndarray, y: np.ndarray, tr: np.ndarray, te: np.ndarray, seed: int, max_iter: int) -> np.ndarray:
    """(len(te), K) class probabilities of the ``te`` rows from trees fit on the ``tr`` rows, one
    column per class of ``y`` in sorted order (0 for a class the fold's training rows lack)."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from threadpoolctl import threadpool_limits

    classes = np.unique(y)
    # one OpenMP thread: on a busy 2-core machine spinning threads make the trees 30x slower, not faster
    with threadpool_limits(limits=1, user_api="openmp"):
        clf = HistGradientBoostingClassifier(max_iter=max_iter, random_state=seed)
        clf.fit(X[tr], y[tr])
        p = clf.predict_proba(X[te])
    out = np.zeros((len(te), len(classes)), dtype=np.float64)
    out[:, np.searchsorted(classes, clf.classes_)] = p
    return out


def folds(X: np.ndarray, y: np.ndarray, groups: np.ndarray, n_folds: int, what: str = "classifier"):
    """GroupKFold's (train, test) index pairs, after checking there is something to classify."""
    from sklearn.model_selection import GroupKFold

    if len(np.unique(y)) < 2:
        raise TooFewRecordings(f"{what}: needs two classes of windows (got one)")
    n_groups = len(np.unique(groups))
    if n_groups < n_folds:
        raise TooFewRecordings(f"{what}: {n_groups} recordings, fewer than {n_folds} folds (sensitivity.folds)")
    return list(GroupKFold(n_splits=n_folds).split(X, y, groups))


def out_of_fold(jobs: list, workers: int = 1) -> list[np.ndarray]:
    """Every ``(X, y, groups, n_folds, seed, max_iter, what)`` job's out-of-fold class probabilities,
    (n, K). With ``workers`` > 1 every fold of every job is one task of one pool of one-thread
    processes (the same fits, so the same probabilities)."""
    tasks, where = [], []
    for j, (X, y, groups, n_folds, seed, max_iter, what) in enumerate(jobs):
        for tr, te in folds(X, y, groups, n_folds, what):
            tasks.append((X, y, tr, te, seed, max_iter))
            where.append((j, te))
    if workers > 1 and len(tasks) > 1:
        from concurrent.futures import ProcessPoolExecutor

        from rugbot.workers import pool_options
        with ProcessPoolExecutor(min(workers, len(tasks)), **pool_options(kind="scikit-learn")) as ex:
            parts = list(ex.map(fold_proba, *zip(*tasks)))
    else:
        parts = [fold_proba(*t) for t in tasks]
    out = [np.zeros((len(y), len(np.unique(y))), dtype=np.float64) for _, y, *_ in jobs]
    for (j, te), p in zip(where, parts):
        out[j][te] = p
    return out
