"""The run store: every training run is a :class:`RunSpec` with a stable hash, and its
:class:`RunResult` is cached atomically under ``cache_dir("runs")/<hash>.npz`` (arrays and JSON, no
pickle; each entry carries its key and a SHA-256 of its payload, checked on every read).

A spec holds exactly what the result depends on: the model and its own hyper-parameters, the
training values it uses (none for logistic regression), the regime, the feature ablation, the
seed, the window width, the subsampling, and a hash of the frame-table rows the regime trains
and is evaluated on. So a rerun of a notebook reuses every cached run, a changed parameter
reruns only the runs that read it, and new data retrains. Later sections share runs: the mixed
Transformer with seed 0 and the full feature set is one spec, trained once, whichever table
asks for it.

Regimes (paper §2.6): ``mixed`` = sim train + real train, ``real_only`` = real train,
``synthetic_only`` = sim train. Every run is evaluated on the real val and real test clips.

:func:`run_many` is the local executor: cached runs come straight from the store, the rest run
one per process with one torch thread each ("one run per core"), or in this process with all
cores when ``workers`` is 1.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
import time
import weakref
from concurrent.futures import ProcessPoolExecutor, as_completed
import copy
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot import metrics, models
from rugbot.engine.config import EngineConfig, resolve
from rugbot.progress import headless, note
from rugbot.cache import atomic_path, cache_dir, quarantine
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS, FrameTableError, ablation_mask, validate_frame_table
from rugbot.params import MODELS, REGIMES, Params, stable_hash
from rugbot.taxonomy import N_CLASSES, NAMES
from rugbot.windows import from_frame_table
from rugbot.workers import pool_options

STORE_VERSION = 3   # bump when the meaning of a stored result changes (2: checked .npz, no pickle;
                    # 3: test curve and every weights option's scores in the history)


# ------------------------------------------------------------------------------------------
# Regimes and input checks
# ------------------------------------------------------------------------------------------
def regime_rows(df: pd.DataFrame, regime: str) -> dict[str, np.ndarray]:
    """Boolean row masks of the training, validation and test rows of a regime."""
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r} (allowed: {', '.join(REGIMES)})")

    def eq(col: str, value: str) -> np.ndarray:   # compared in the column's own dtype, not as an object
        return df[col].eq(value).to_numpy(dtype=bool, na_value=False)   # array (paper table, 3 regimes: 0.59 -> 0.07 s)

    dom = {d: eq("domain", d) for d in ("sim", "real")}
    split = {s: eq("split", s) for s in ("train", "val", "test")}
    sim_train = dom["sim"] & split["train"]
    real_train = dom["real"] & split["train"]
    train = {"mixed": sim_train | real_train, "real_only": real_train, "synthetic_only": sim_train}[regime]
    return {"train": train, "val": dom["real"] & split["val"], "test": dom["real"] & split["test"]}


def check_frame_table(df: pd.DataFrame, regime: str, name: str = "frame table") -> dict[str, np.ndarray]:
    """Refuse, before any training, a table a run cannot use -- one line naming the table and the problem.

    The contract checks of :func:`rugbot.features.validate_frame_table` (columns, finite
    features, labels 0..6, consecutive frames), plus: exactly the contract's columns, no empty
    train / val / test split for the regime, every class present in training. Returns the
    regime's row masks.
    """
    validate_frame_table(df, name)
    extra = [c for c in df.columns if c not in FRAME_COLUMNS]
    if extra:
        raise FrameTableError(f"{name}: {len(df.columns)} columns, expected {len(FRAME_COLUMNS)}; unexpected {extra}")
    rows = regime_rows(df, regime)
    where = {"train": "sim+real train" if regime == "mixed" else ("real train" if regime == "real_only" else "sim train"),
             "val": "real val", "test": "real test"}
    for part, m in rows.items():
        if not m.any():
            raise FrameTableError(f"{name}: regime {regime}: the {part} split is empty (no {where[part]} rows)")
    present = np.bincount(df["label"].to_numpy()[rows["train"]].astype(np.int64), minlength=N_CLASSES)
    if (present == 0).any():
        miss = ", ".join(NAMES[c] for c in np.flatnonzero(present == 0))
        raise FrameTableError(f"{name}: regime {regime}: class(es) {miss} missing from the training rows ({where['train']})")
    return rows


# id(df) -> (weakref to df, per-row hashes, {regime: data hash}): a table is hashed once, and each
# regime's hash once (the paper grid's 27 specs of one table took 8.1 s of one core before its pool
# started, when every spec hashed its regime's rows again; 0.35 s now)
_ROW_HASHES: dict[int, tuple] = {}


def _hashes(df: pd.DataFrame) -> tuple:
    hit = _ROW_HASHES.get(id(df))
    if hit is not None and hit[0]() is df and len(hit[1]) == len(df):
        return hit
    cols = [c for c in FRAME_COLUMNS if c in df.columns]     # a broken table is refused later, by check_frame_table
    h = pd.util.hash_pandas_object(df[cols], index=False).to_numpy()
    hit = _ROW_HASHES[id(df)] = (weakref.ref(df, lambda _, i=id(df): _ROW_HASHES.pop(i, None)), h, {})
    return hit


def data_hash(df: pd.DataFrame, regime: str) -> str:
    """Hash of the content of the rows a regime trains and is evaluated on."""
    _, row_hashes, by_regime = _hashes(df)
    if regime not in by_regime:
        rows = regime_rows(df, regime)
        sel = rows["train"] | rows["val"] | rows["test"]
        by_regime[regime] = hashlib.sha256(np.ascontiguousarray(row_hashes[sel]).tobytes()).hexdigest()[:16]
    return by_regime[regime]


# ------------------------------------------------------------------------------------------
# Specs and results
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """Everything a run's result depends on. ``key`` is its stable hash.

    ``train`` is the network's resolved engine config (None for logistic regression): the one the
    run trains with, and, through :meth:`EngineConfig.key`, the one its key hashes."""

    model: str
    hyper: dict
    train: EngineConfig | None
    regime: str
    ablation: str
    seed: int
    width: int
    max_train_windows: int | None
    subsample_seed: int
    data_hash: str
    version: int = STORE_VERSION
    train_subset: dict | None = None   # notebook 12's training frames (rugbot.data_volume.training_rows); None: every train window

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r} (allowed: {', '.join(MODELS)})")
        if self.regime not in REGIMES:
            raise ValueError(f"unknown regime {self.regime!r} (allowed: {', '.join(REGIMES)})")
        ablation_mask(self.ablation)   # validates the name

    def as_dict(self) -> dict:
        """The spec as JSON-friendly values (what the key hashes and a stored result keeps)."""
        d = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)}
        d["train"] = self.train.key() if self.train is not None else {}
        if d["train_subset"] is None:   # absent unless set: every other run keeps the key it had
            del d["train_subset"]
        return d

    @property
    def key(self) -> str:
        return stable_hash(self.as_dict())

    def label(self) -> str:
        sub = self.train_subset
        frames = f"/{sub['real']}+{sub['sim']}frames" if sub else ""    # notebook 12: real + sim training frames
        return f"{self.model}/{self.regime}/{self.ablation}/seed{self.seed}{frames}"


def make_spec(params: Params, frame_table: pd.DataFrame, model: str, regime: str = "mixed",
              ablation: str = "full", seed: int | None = None) -> RunSpec:
    """The spec of one run, reading from ``params`` only the values this model depends on."""
    seed = params.train.seeds[0] if seed is None else seed
    return RunSpec(
        model=model, hyper=models.hyper_params(model, params), train=resolve(params.train, model, models=params.models, width=params.windows.width),
        regime=regime, ablation=ablation, seed=int(seed),
        width=1 if model == "logreg_frame" else params.windows.width,   # per-frame LogReg reads the centre only
        max_train_windows=params.train.max_train_windows, subsample_seed=params.seed,
        data_hash=data_hash(frame_table, regime))


@dataclass
class RunResult:
    spec: dict
    key: str
    train_windows: int
    test: dict                   # metrics.evaluate on real test
    val: dict                    # ... on real val
    y_true: np.ndarray           # real test labels
    y_pred: np.ndarray           # real test predictions
    proba: np.ndarray            # (n_test, 7) float32
    clips: np.ndarray            # test clip id of each window
    state: bytes                 # weights (torch.save of the state_dict / .npz of the LogReg arrays)
    history: dict                # loss curve, val F1 per epoch, epoch seconds, windows/s
    wall_s: float
    versions: dict
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S"))
    cached: bool = False         # set when read back from the store

    @property
    def macro_f1(self) -> float:
        return self.test["macro_f1"]

    @property
    def val_macro_f1(self) -> float:
        return self.val["macro_f1"]

    def ci(self, n_boot: int = 1000, seed: int = 0) -> tuple[float, float]:
        """95% bootstrap interval of test macro-F1 over test clips."""
        return metrics.bootstrap_ci(self.y_true, self.y_pred, self.clips, n_boot, seed)

    def model(self, eval_batch_size: int | None = None):
        """The trained model, rebuilt from the stored weights (evaluating ``eval_batch_size`` windows
        a pass: ``params.train.eval_batch_size``; the default when None)."""
        s = self.spec
        train = EngineConfig.from_key(s["train"], eval_batch_size) if s["model"] in models.NEURAL else None
        m = models.build(s["model"], s["hyper"], train, seed=s["seed"], progress=False)
        return m.load_state_bytes(self.state, len(FEATURE_NAMES))


def _versions() -> dict:
    """The versions a stored run records; scikit-learn's from its installed metadata (the same
    string as ``sklearn.__version__``), so a network's run does not import it for the string."""
    import torch
    return {"python": platform.python_version(), "numpy": np.__version__, "pandas": pd.__version__,
            "torch": torch.__version__, "scikit-learn": importlib.metadata.version("scikit-learn")}


def store_path(key: str) -> Path:
    return cache_dir("runs") / f"{key}.npz"


_ARRAYS = ("y_true", "y_pred", "proba", "clips")
_META = ("spec", "key", "train_windows", "test", "val", "history", "wall_s", "versions", "created")


def _digest(meta: str, arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the metadata and every array (dtype, shape, bytes): what the entry claims to hold."""
    h = hashlib.sha256(meta.encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def load(spec: RunSpec) -> RunResult | None:
    """The stored result of ``spec``, or None (not stored, or stored but broken: then it is moved
    aside with a one-line warning, and the caller recomputes it).

    An entry is an ``.npz`` read with ``allow_pickle=False`` -- plain arrays and JSON, so a store
    from anyone else cannot run code on load -- and it is used only when it says it is this
    spec's result (its key) and its payload matches its SHA-256.
    """
    return load_key(spec.key)


def load_key(key: str) -> RunResult | None:
    """The stored result with run key ``key`` (:func:`load`'s checks), or None."""
    p = store_path(key)
    if not p.exists():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            meta_s = str(z["meta"])
            arrays = {k: z[k] for k in _ARRAYS}
            state = z["state"].tobytes()
            stored = str(z["sha256"])
        arrays["state"] = np.frombuffer(state, np.uint8)
        if _digest(meta_s, arrays) != stored:
            quarantine(p, "run store", "checksum mismatch (the file was changed or cut short after it was written)")
            return None
        meta = json.loads(meta_s)
    except Exception as e:  # truncated zip, missing member, bad JSON: all the same to the caller
        quarantine(p, "run store", f"unreadable ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})")
        return None
    if meta.get("key") != key:
        quarantine(p, "run store", f"holds run {meta.get('key')!r}, not {key!r} (copied onto another run's name?)")
        return None
    r = RunResult(**{k: meta[k] for k in _META}, **{k: arrays[k] for k in _ARRAYS}, state=state)
    r.cached = True
    return r


def save(result: RunResult) -> Path:
    """Write ``result`` atomically as a checked ``.npz`` (see :func:`load`)."""
    p = store_path(result.key)
    meta = json.dumps({k: getattr(result, k) for k in _META}, sort_keys=True, default=_json_default)
    arrays = {k: np.asarray(getattr(result, k)) for k in _ARRAYS}
    arrays["clips"] = arrays["clips"].astype(str)
    arrays["state"] = np.frombuffer(result.state, np.uint8)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(meta), sha256=np.array(_digest(meta, arrays)), **arrays)
    return p


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"run store: {type(o).__name__} is not JSON")


# ------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------
def datasets(spec: RunSpec, frame_table: pd.DataFrame, name: str = "frame table"):
    """(train, val, test) as (Windows, labels, clip ids), after the input checks."""
    rows = check_frame_table(frame_table, spec.regime, name)
    width = max(spec.width, 1)
    w = from_frame_table(frame_table, width, ablation_mask(spec.ablation), name)
    y = frame_table["label"].to_numpy().astype(np.int64)
    clips = frame_table["episode"].astype(str).to_numpy()
    out = []
    for part in ("train", "val", "test"):
        r = np.flatnonzero(rows[part])
        if part == "train" and spec.train_subset is not None:
            from rugbot.data_volume import training_rows
            r = training_rows(frame_table, rows[part], spec.train_subset, name)
        if part == "train" and spec.max_train_windows and len(r) > spec.max_train_windows:
            rng = np.random.default_rng(spec.subsample_seed)
            r = np.sort(rng.choice(r, spec.max_train_windows, replace=False))
            if len(np.unique(y[r])) < N_CLASSES:
                raise FrameTableError(f"{name}: train.max_train_windows={spec.max_train_windows} leaves a class without training windows")
        out.append((w.subset(r), y[r], clips[r]))
    return out


def run(spec: RunSpec, frame_table: pd.DataFrame, progress: bool = True, threads: int | None = None,
        name: str = "frame table") -> RunResult:
    """The result of ``spec``: from the store when cached, else trained (with ``threads`` torch
    threads; None = all cores), evaluated and stored."""
    cached = load(spec)
    if cached is not None:
        return cached
    (xtr, ytr, _), (xva, yva, _), (xte, yte, cte) = datasets(spec, frame_table, name)
    from rugbot.train import torch_threads   # here: reading stored runs needs no torch
    t0 = time.perf_counter()
    with torch_threads(threads if spec.model in models.NEURAL else 0):
        m = models.build(spec.model, spec.hyper, spec.train, seed=spec.seed, progress=progress)
        if hasattr(m, "desc"):
            m.desc = spec.label()
        m.fit(xtr, ytr, val=(xva, yva), test=(xte, yte))   # neural runs record the test curve, for the report only
        proba = m.predict_proba(xte).astype(np.float32)
        pred = proba.argmax(1)
        pva = m.predict(xva)
    wall = time.perf_counter() - t0
    h = m.history
    hist = asdict(h) if h is not None else {"converged": m.converged, "blas_threads": m.blas_threads}
    result = RunResult(spec=spec.as_dict(), key=spec.key, train_windows=len(xtr),
                       test=metrics.evaluate(yte, pred), val=metrics.evaluate(yva, pva),
                       y_true=yte, y_pred=pred, proba=proba, clips=cte, state=m.state_bytes(),
                       history=hist, wall_s=wall, versions=_versions())
    save(result)
    return result


_WORKER_TABLE: pd.DataFrame | None = None


def _init_worker(frame_table: pd.DataFrame) -> None:
    global _WORKER_TABLE
    import torch

    torch.set_num_threads(1)
    _WORKER_TABLE = frame_table


def _work(spec: RunSpec) -> RunResult:
    # in a paper run a worker notes its epochs (rugbot.progress); interactively it stays quiet
    return run(spec, _WORKER_TABLE, progress=headless(), threads=1)


# relative training cost per window: fp32 seconds of each mixed run of notebook 04 at paper
# scale (one core) over the windowed LogReg's 364 s -- only for ordering the work
_MODEL_COST = {"logreg_frame": 0.2, "logreg_window": 1.0, "lstm": 5.5, "conv1d": 0.55, "transformer": 5.0}


def run_many(specs: list[RunSpec], frame_table: pd.DataFrame, workers: int = 1, progress: bool = True,
             threads: int | None = None) -> list[RunResult]:
    """Results of all ``specs`` in order. Cached ones are read; the rest are trained, in
    ``workers`` processes with one thread each when ``workers`` > 1 (one run per core), or here
    with ``threads`` torch threads when ``workers`` is 1.

    With ``workers`` > 1 every run trains on one thread, a lone one too (in this process, without
    a pool): a run's floating-point result depends on its thread count, so it must not depend on
    how many other runs happen to be missing from the store. A grid stopped part-way and run again
    trains what is missing and gives the results of one uninterrupted run (tests/test_resume.py)."""
    by_key: dict[str, RunResult] = {}
    todo: dict[str, RunSpec] = {}
    for s in specs:
        r = load(s)
        if r is not None:
            by_key[s.key] = r
        else:
            todo.setdefault(s.key, s)
    if todo:
        for s in todo.values():                      # refuse bad input before any training starts
            check_frame_table(frame_table, s.regime)
        n_train = {r: int(regime_rows(frame_table, r)["train"].sum()) for r in {s.regime for s in todo.values()}}
        cost = {k: n_train[s.regime] * _MODEL_COST[s.model] for k, s in todo.items()}
        done = _Done(cost, len(by_key), progress)
        if workers <= 1 or len(todo) == 1:
            # a lone run of a pool trains here on the pool's one thread: a run's thread count (which
            # its bits depend on) follows from the params alone, never from what the store holds
            lone = threads if workers <= 1 else 1
            for k, s in todo.items():
                by_key[k] = run(s, frame_table, progress=progress, threads=lone)
                done(k, by_key[k])
        else:
            with ProcessPoolExecutor(min(workers, len(todo)), **pool_options(_init_worker, frame_table)) as ex:
                # longest first, so a long run does not start last while the other cores idle
                order = sorted(todo, key=lambda k: -cost[k])
                futs = {ex.submit(_work, todo[k]): k for k in order}
                if progress:
                    note(f"runs: {len(todo)} to train in {min(workers, len(todo))} worker processes, "
                         f"{len(by_key)} read from the run store")
                for f in as_completed(futs):
                    k = futs[f]
                    by_key[k] = f.result()
                    done(k, by_key[k])
    return [by_key[s.key] for s in specs]


class _Done:
    """One line per finished run, with an estimate of the time left from the runs' relative costs."""

    def __init__(self, cost: dict[str, float], n_cached: int, progress: bool):
        self.cost, self.total, self.progress = cost, sum(cost.values()), progress
        self.done_cost, self.n, self.t0 = 0.0, 0, time.perf_counter()

    def __call__(self, key: str, r: RunResult) -> None:
        self.n += 1
        self.done_cost += self.cost[key]
        if not self.progress:
            return
        el = time.perf_counter() - self.t0
        left = el / self.done_cost * (self.total - self.done_cost) if self.done_cost else 0.0
        eta = (f"; ~{left / 60:.0f} min left" if left >= 90 else f"; ~{left:.0f} s left") if self.n < len(self.cost) \
            else f"; all {self.n} in {el / 60:.1f} min"
        note(f"run {self.n}/{len(self.cost)} done: {r.spec['model']}/{r.spec['regime']}/{r.spec['ablation']}/"
             f"seed{r.spec['seed']}: test macro-F1 {r.macro_f1:.3f}, trained in {r.wall_s:.0f} s{eta}")
