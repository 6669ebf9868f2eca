"""scikit-learn heads on frozen per-frame features (paper §2.5).

* ``linear``: ``StandardScaler`` -> ``LogisticRegression`` (the linear probe; 768-d SigLIP or HOG).
* ``mlp``: ``StandardScaler`` -> ``MLPClassifier(hidden_layer_sizes=(256,))`` -- two weight layers
  (768 -> 256 -> 7), ReLU, Adam (scikit-learn defaults otherwise).
* ``fusion``: ``StandardScaler`` -> ``LogisticRegression`` on [SigLIP 768 | kinematics 13] = 781-d.

``balanced=True`` weights classes inversely to their training frequency (``class_weight='balanced'``
for logistic regression, the same weights as ``sample_weight`` for the MLP), as every model of the
paper does (§2.1).

Fitting and scoring run with one BLAS thread: these problems are small (a few thousand rows), and
on a busy 2-core machine multi-threaded BLAS made a 144 x 5,940 logistic regression ~30x slower
(7 s against 0.24 s, measured here).
"""
from __future__ import annotations

import warnings

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import LogisticRegression
from sklearn.neural_network import MLPClassifier
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.class_weight import compute_sample_weight
from threadpoolctl import threadpool_limits

from rugbot.metrics import macro_f1

HEADS = ("linear", "mlp", "fusion")


def make_head(kind: str, C: float = 1.0, max_iter: int = 1000, hidden: tuple[int, ...] = (256,),
              mlp_max_iter: int = 300, balanced: bool = True, seed: int = 0) -> Pipeline:
    if kind in ("linear", "fusion"):
        clf = LogisticRegression(C=C, max_iter=max_iter, class_weight="balanced" if balanced else None, random_state=seed)
    elif kind == "mlp":
        clf = MLPClassifier(hidden_layer_sizes=tuple(hidden), max_iter=mlp_max_iter, random_state=seed)
    else:
        raise ValueError(f"unknown head {kind!r} (allowed: {', '.join(HEADS)})")
    return make_pipeline(StandardScaler(), clf)


def head_from_params(kind: str, vp, seed: int = 0) -> Pipeline:
    """A head with the hyper-parameters of ``params.vision``."""
    return make_head(kind, C=vp.probe_C, max_iter=vp.probe_max_iter, hidden=vp.mlp_hidden,
                     mlp_max_iter=vp.mlp_max_iter, balanced=vp.balanced, seed=seed)


def fit(head: Pipeline, X: np.ndarray, y: np.ndarray, balanced: bool = True) -> tuple[Pipeline, bool]:
    """Fit ``head``; returns it and whether the solver converged."""
    y = np.asarray(y)
    kw = {}
    if balanced and isinstance(head[-1], MLPClassifier):
        kw = {head.steps[-1][0] + "__sample_weight": compute_sample_weight("balanced", y)}
    with warnings.catch_warnings(record=True) as caught, threadpool_limits(1):
        warnings.simplefilter("always", ConvergenceWarning)
        head.fit(np.asarray(X, np.float32), y, **kw)
    return head, not any(issubclass(w.category, ConvergenceWarning) for w in caught)


def score(head: Pipeline, X: np.ndarray, y: np.ndarray) -> float:
    """Macro-F1 of ``head`` on (X, y) (nan when there is nothing to score)."""
    if len(y) == 0:
        return float("nan")
    with threadpool_limits(1):
        pred = head.predict(np.asarray(X, np.float32))
    return macro_f1(np.asarray(y), pred)


def fuse(embeddings: np.ndarray, kinematics: np.ndarray) -> np.ndarray:
    """[SigLIP | kinematics] per frame: (n, 768) + (n, 13) -> (n, 781)."""
    if len(embeddings) != len(kinematics):
        raise ValueError(f"fuse: {len(embeddings)} embeddings but {len(kinematics)} kinematic rows")
    return np.concatenate([np.asarray(embeddings, np.float32), np.asarray(kinematics, np.float32)], axis=1)
