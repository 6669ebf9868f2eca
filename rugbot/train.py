"""The training engine shared by the three networks (paper §2.4): :func:`fit`.

Weighted cross-entropy (eq. 2) with w_c proportional to 1 / training frequency, Adam (lr 1e-3),
batch 512, 12 epochs -- all from ``params.train``, resolved once into an
:class:`~rugbot.engine.config.EngineConfig` (:func:`rugbot.engine.config.resolve`) that ``fit``
and the models read. Deterministic for a given seed on the CPU (and a given thread count): the
seed fixes the initial weights, dropout and the batch order. Windows are gathered by index from
one contiguous feature tensor per batch (no DataLoader, no per-sample Python); evaluation runs
under ``torch.inference_mode`` in batches of ``train.eval_batch_size``. One progress bar per run;
the per-epoch loss, validation (and, for the report only, test) macro-F1 and wall time are
recorded in the run's :class:`History`.

The named options beside the paper's path live in :mod:`rugbot.engine`: the precision of the
forward pass (:mod:`~rugbot.engine.precision`), dropout masks (:mod:`~rugbot.engine.dropout`),
attention cores (:mod:`~rugbot.engine.attention`), the fused LSTM (:mod:`~rugbot.engine.lstm`) and
which weights a run keeps (:mod:`~rugbot.engine.averaging`). ``docs/engine.md`` says what each
does and what it measured.
"""
from __future__ import annotations

import contextlib
import io
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rugbot import metrics
from rugbot.engine.averaging import Candidates
from rugbot.engine.config import EngineConfig
from rugbot.engine.dropout import use_packed_dropout
from rugbot.engine.precision import autocast, forward_fn
from rugbot.params import WEIGHTS, TrainParams
from rugbot.progress import bar as progress_bar
from rugbot.taxonomy import N_CLASSES
from rugbot.windows import Windows

EVAL_BATCH = TrainParams.model_fields["eval_batch_size"].default


def class_weights(y: np.ndarray, n_classes: int = N_CLASSES) -> np.ndarray:
    """w_c = N / (C * n_c): inversely proportional to training frequency (mean weight per frame = 1).

    Refuses a class that does not occur (its weight would be infinite).
    """
    counts = np.bincount(np.asarray(y, dtype=np.int64), minlength=n_classes).astype(np.float64)
    if (counts == 0).any():
        from rugbot.taxonomy import NAMES
        missing = [NAMES[c] if c < len(NAMES) else str(c) for c in np.flatnonzero(counts == 0)]
        raise ValueError(f"training labels: class(es) {', '.join(missing)} missing (weights are 1/frequency)")
    return (counts.sum() / (n_classes * counts)).astype(np.float32)


@dataclass
class History:
    loss: list[float] = field(default_factory=list)      # mean training loss per epoch
    val_f1: list[float] = field(default_factory=list)    # validation macro-F1 after each epoch
    test_f1: list[float] = field(default_factory=list)   # test macro-F1 after each epoch (report only)
    ema_val_f1: list[float] = field(default_factory=list)   # ... of the moving average (weights=ema) after each epoch
    ema_test_f1: list[float] = field(default_factory=list)
    epoch_s: list[float] = field(default_factory=list)   # wall seconds per epoch
    windows_per_s: float = 0.0
    weights: str = "last"                                # the option whose weights the run kept
    engine: dict = field(default_factory=dict)           # the EngineConfig it trained with (its key)
    # each weights option's {"val_f1", "test_f1", "epoch"} (epoch: the one best_val picked)
    candidates: dict = field(default_factory=dict)


def set_threads(threads: int | None) -> int:
    n = threads or os.cpu_count() or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


@contextlib.contextmanager
def torch_threads(threads: int | None):
    """Train with ``threads`` torch threads (None: all cores; 0: leave them as they are), and give
    the process its own count back after: a run trained in a notebook's kernel leaves the cells
    after it the threads they had."""
    before = torch.get_num_threads()
    if threads != 0:
        set_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@torch.inference_mode()
def predict_logits(module: nn.Module, windows: Windows, batch_size: int = EVAL_BATCH,
                   precision: str = "fp32") -> np.ndarray:
    """(n, C) logits of every window, in large batches, gathered by index."""
    module.eval()
    dev = next(module.parameters()).device
    x = torch.from_numpy(windows.features).to(dev)
    idx = torch.from_numpy(windows.index).to(dev)
    out = []
    with autocast(precision, dev.type):
        for b in range(0, len(idx), batch_size):
            out.append(module(x[idx[b:b + batch_size]]).float().cpu())
    return torch.cat(out).numpy() if out else np.zeros((0, N_CLASSES), np.float32)


def _f1(module: nn.Module, data: tuple[Windows, np.ndarray] | None, batch_size: int) -> float | None:
    if data is None or not len(data[0]):
        return None
    return metrics.macro_f1(data[1], predict_logits(module, data[0], batch_size).argmax(1))


def fit(module: nn.Module, windows: Windows, y: np.ndarray, cfg: EngineConfig, seed: int = 0,
        val: tuple[Windows, np.ndarray] | None = None, progress: bool = True, desc: str = "train",
        test: tuple[Windows, np.ndarray] | None = None) -> History:
    """Train ``module`` in place on ``windows`` / ``y`` with weighted cross-entropy (eq. 2).

    After each epoch the validation (and, for the report, the test) macro-F1 is recorded; at the
    end the module holds the weights ``cfg.weights`` names (see :class:`Candidates`), and the
    history holds every option's scores."""
    dev = torch.device(cfg.device)
    torch.manual_seed(seed)
    if cfg.dropout_masks in ("packed", "fused"):
        use_packed_dropout(module, fused=cfg.dropout_masks == "fused")
    module.to(dev)
    w = torch.from_numpy(class_weights(y)).to(dev)
    x = torch.from_numpy(windows.features).to(dev)  # (n_frames, F), shared, never copied on the CPU
    idx = torch.from_numpy(windows.index)            # (n, W)
    yt = torch.from_numpy(np.array(y, dtype=np.int64))   # a copy: pandas arrays may be read-only
    forward = forward_fn(module, cfg.precision, dev.type)
    n = len(idx)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    n_batches = (n + cfg.batch_size - 1) // cfg.batch_size
    hist = History(weights=cfg.weights, engine=cfg.key())
    cand = Candidates(module, cfg.epochs, n_batches, cfg.swa_epochs, cfg.ema_epochs)
    bar = progress_bar(total=cfg.epochs * n_batches, desc=desc, unit="batch", disable=not progress, leave=False,
                       every_s=300)
    t_all = time.perf_counter()
    for epoch in range(cfg.epochs):
        module.train()
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        total = torch.zeros(())
        for b in range(0, n, cfg.batch_size):
            rows = perm[b:b + cfg.batch_size]
            xb, yb = x[idx[rows].to(dev)], yt[rows].to(dev)   # (B, W, F), (B,)
            logits = forward(xb)                        # (B, C)
            nll = F.cross_entropy(logits.float(), yb, reduction="none")
            loss = (w[yb] * nll).sum() / len(yb)        # eq. 2: (1/N) sum_i w_{y_i} (-log p)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            cand.step()
            total += loss.detach() * len(yb)
            bar.update(1)
        hist.loss.append(float(total) / n)
        hist.epoch_s.append(time.perf_counter() - t0)
        vf = _f1(module, val, cfg.eval_batch_size)
        if vf is not None:
            hist.val_f1.append(vf)
        tf = _f1(module, test, cfg.eval_batch_size)
        if tf is not None:
            hist.test_f1.append(tf)
        cand.epoch_end(epoch, vf)
        if vf is not None:            # the moving average's curve: how much its score still moves per epoch
            live = cand.weights("last")
            module.load_state_dict(cand.weights("ema"))
            hist.ema_val_f1.append(_f1(module, val, cfg.eval_batch_size))
            if tf is not None:
                hist.ema_test_f1.append(_f1(module, test, cfg.eval_batch_size))
            module.load_state_dict(live)
        bar.set_postfix(epoch=f"{epoch + 1}/{cfg.epochs}", loss=f"{hist.loss[-1]:.4f}",
                        **({"val_f1": f"{hist.val_f1[-1]:.3f}"} if hist.val_f1 else {}))
    bar.close()
    hist.windows_per_s = cfg.epochs * n / max(time.perf_counter() - t_all, 1e-9)
    kept = cand.weights(cfg.weights)
    if val is not None and len(val[0]):
        # last and ema were scored at the last epoch's end, on these very weights: read, not rescored
        scored = {"last": (hist.val_f1[-1], hist.test_f1[-1] if hist.test_f1 else None),
                  "ema": (hist.ema_val_f1[-1], hist.ema_test_f1[-1] if hist.ema_test_f1 else None)}
        for name in WEIGHTS:
            if name in scored:
                vf, tf = scored[name]
            else:
                module.load_state_dict(cand.weights(name))
                vf, tf = _f1(module, val, cfg.eval_batch_size), _f1(module, test, cfg.eval_batch_size)
            hist.candidates[name] = {"val_f1": vf, "test_f1": tf,
                                     "epoch": cand.best_epoch + 1 if name == "best_val" else cfg.epochs}
    module.load_state_dict(kept)
    module.eval()
    return hist


class TorchClassifier:
    """The scikit-learn surface over a torch module: ``fit`` / ``predict`` / ``predict_proba``.

    Subclasses implement :meth:`build` (the ``nn.Module`` for ``n_features``) and keep their
    hyper-parameters in ``__init__``.
    """

    def __init__(self, train: EngineConfig, seed: int = 0, progress: bool = True):
        self.train = train
        self.seed = seed
        self.progress = progress
        self.module: nn.Module | None = None
        self.history: History | None = None
        self.desc = type(self).__name__      # what the progress bar / lines call this run

    def build(self, n_features: int) -> nn.Module:  # pragma: no cover - abstract
        raise NotImplementedError

    def fit(self, windows: Windows, y, val: tuple[Windows, np.ndarray] | None = None,
            test: tuple[Windows, np.ndarray] | None = None) -> "TorchClassifier":
        torch.manual_seed(self.seed)
        self.module = self.build(windows.n_features)
        self.history = fit(self.module, windows, np.asarray(y), self.train, self.seed, val=val,
                           progress=self.progress, desc=self.desc, test=test)
        return self

    def predict_proba(self, windows: Windows) -> np.ndarray:
        logits = predict_logits(self.module, windows, self.train.eval_batch_size)
        return torch.softmax(torch.from_numpy(logits), 1).numpy()

    def predict(self, windows: Windows) -> np.ndarray:
        return predict_logits(self.module, windows, self.train.eval_batch_size).argmax(1)

    # weights as bytes (the run store keeps them)
    def state_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save({k: v.detach().cpu() for k, v in self.module.state_dict().items()}, buf)
        return buf.getvalue()

    def load_state_bytes(self, blob: bytes, n_features: int) -> "TorchClassifier":
        self.module = self.build(n_features)
        self.module.load_state_dict(torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu"))
        self.module.eval()
        return self
