"""Logistic regression (paper §2.4): scikit-learn, ``StandardScaler`` then
``LogisticRegression(class_weight='balanced')``, on the centre frame (13-d, ``window=False``)
or on the flattened window (W*F = 143-d, ``window=True``; this form materialises the windows,
n x 143 float32, ~170 MB at paper scale).

scikit-learn is imported where it is used: every section's kernel imports this module (through
the run store), and most only read stored results; the import was 2.3 s of each kernel's start
on the host without AMX (``python -X importtime``).

BLAS threads (``models.logreg.threads``): lbfgs spends its time in OpenBLAS products (numpy's and
scipy's), which start one thread per core in every process unless told otherwise -- in each of a
pool's one-thread workers too, where two workers' spinning threads on two cores made the paper's
windowed fit 6.0x slower than on one thread each (``benchmarks/logreg_threads.py --profile paper``,
a 2-core AMD host). The default (None) leaves them so, as the committed runs fitted. ``threads: 1``
fits and predicts on one: the same function, but lbfgs stops at ``max_iter`` unconverged at paper
scale, so the order of a product's sums moves its weights (and with the default, they follow the
host's core count)."""
from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np

from rugbot.params import LogRegParams
from rugbot.windows import Windows

_P = LogRegParams()   # the defaults live in rugbot/params/


def blas_thread_count() -> int:
    """The threads this process's BLAS libraries would use now (the largest, if they differ)."""
    from threadpoolctl import threadpool_info
    return max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=1)


@contextlib.contextmanager
def blas_threads(threads: int | None):
    """Fit and predict on ``threads`` BLAS threads (None: as the process has them, by default one
    per core); the process's own count comes back after."""
    if threads is None:
        yield
        return
    import sklearn.linear_model  # noqa: F401  (loads scipy's OpenBLAS: a limit reaches only the libraries loaded)
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=threads, user_api="blas"):
        yield


class LogRegClassifier:
    def __init__(self, window: bool = False, C: float = _P.C, max_iter: int = _P.max_iter, threads: int | None = _P.threads,
                 seed: int = 0, progress: bool = True):
        self.window, self.C, self.max_iter, self.threads, self.seed = window, C, max_iter, threads, seed
        self.pipe = None
        self.history = None
        self.converged = None
        self.blas_threads = None   # the BLAS threads the fit ran on (a run's history records it)

    def _x(self, windows: Windows) -> np.ndarray:
        return windows.flat() if self.window else windows.center()   # (n, W*F) or (n, F)

    def fit(self, windows: Windows, y, val=None, test=None) -> "LogRegClassifier":   # val / test: no epochs to score
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        self.pipe = make_pipeline(StandardScaler(), LogisticRegression(
            C=self.C, class_weight="balanced", max_iter=self.max_iter, random_state=self.seed))
        with warnings.catch_warnings(record=True) as caught, blas_threads(self.threads):
            warnings.simplefilter("always", ConvergenceWarning)
            self.blas_threads = blas_thread_count()
            self.pipe.fit(self._x(windows), np.asarray(y))
        self.converged = not any(issubclass(w.category, ConvergenceWarning) for w in caught)
        return self

    def predict_proba(self, windows: Windows) -> np.ndarray:
        with blas_threads(self.threads):
            p = self.pipe.predict_proba(self._x(windows))
        out = np.zeros((len(p), 7), dtype=np.float64)       # classes the model saw, in place
        out[:, self.pipe.classes_] = p
        return out

    def predict(self, windows: Windows) -> np.ndarray:
        with blas_threads(self.threads):
            return self.pipe.predict(self._x(windows))

    # The fitted state as plain arrays in an .npz (no pickle: loading a stored run never runs code)
    _SCALER = ("mean_", "var_", "scale_", "n_samples_seen_")
    _LR = ("coef_", "intercept_", "classes_", "n_iter_")

    def state_bytes(self) -> bytes:
        sc, lr = self.pipe[0], self.pipe[-1]
        arrays = {f"scaler.{a}": np.asarray(getattr(sc, a)) for a in self._SCALER}
        arrays |= {f"lr.{a}": np.asarray(getattr(lr, a)) for a in self._LR}
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    def load_state_bytes(self, blob: bytes, n_features: int) -> "LogRegClassifier":
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            sc = StandardScaler()
            lr = LogisticRegression(C=self.C, class_weight="balanced", max_iter=self.max_iter, random_state=self.seed)
            for a in self._SCALER:
                v = z[f"scaler.{a}"]
                setattr(sc, a, v if v.ndim else v.item())
            for a in self._LR:
                setattr(lr, a, z[f"lr.{a}"])
            sc.n_features_in_ = lr.n_features_in_ = int(z["lr.coef_"].shape[1])
        self.pipe = make_pipeline(sc, lr)
        return self
