"""Logistic regression (paper §2.4): scikit-learn, ``StandardScaler`` then
``LogisticRegression(class_weight='balanced')``, on the centre frame (13-d, ``window=False``)
or on the flattened window (W*F = 143-d, ``window=True``; this form materialises the windows,
n x 143 float32, ~170 MB at paper scale)."""
from __future__ import annotations

import io
import pickle
import warnings

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from rugbot.params import LogRegParams
from rugbot.windows import Windows

_P = LogRegParams()   # the defaults live in rugbot/params.py


class LogRegClassifier:
    def __init__(self, window: bool = False, C: float = _P.C, max_iter: int = _P.max_iter, seed: int = 0, progress: bool = True):
        self.window, self.C, self.max_iter, self.seed = window, C, max_iter, seed
        self.pipe = None
        self.history = None
        self.converged = None

    def _x(self, windows: Windows) -> np.ndarray:
        return windows.flat() if self.window else windows.center()   # (n, W*F) or (n, F)

    def fit(self, windows: Windows, y, val=None) -> "LogRegClassifier":
        self.pipe = make_pipeline(StandardScaler(), LogisticRegression(
            C=self.C, class_weight="balanced", max_iter=self.max_iter, random_state=self.seed))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            self.pipe.fit(self._x(windows), np.asarray(y))
        self.converged = not any(issubclass(w.category, ConvergenceWarning) for w in caught)
        return self

    def predict_proba(self, windows: Windows) -> np.ndarray:
        p = self.pipe.predict_proba(self._x(windows))
        out = np.zeros((len(p), 7), dtype=np.float64)       # classes the model saw, in place
        out[:, self.pipe.classes_] = p
        return out

    def predict(self, windows: Windows) -> np.ndarray:
        return self.pipe.predict(self._x(windows))

    def state_bytes(self) -> bytes:
        return pickle.dumps(self.pipe)

    def load_state_bytes(self, blob: bytes, n_features: int) -> "LogRegClassifier":
        self.pipe = pickle.load(io.BytesIO(blob))
        return self
