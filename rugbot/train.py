"""The training engine shared by the three networks (paper §2.4).

Weighted cross-entropy (eq. 2) with w_c proportional to 1 / training frequency, Adam
(lr 1e-3), batch 512, 12 epochs -- all from ``params.train``. Deterministic for a given seed
on CPU (and a given thread count): the seed fixes the initial weights, dropout and the batch
order. One progress bar per run, advancing per batch, showing the epoch and its loss; the
per-epoch loss curve, validation macro-F1 and the wall time are recorded.

Why it is fast on the faithful path: windows are gathered by index from one contiguous
feature tensor per batch (no DataLoader, no per-sample Python), evaluation runs under
``torch.inference_mode`` in large batches. Named faster options, off by default:

* ``precision="bf16"``: ``torch.autocast("cpu", torch.bfloat16)`` for the forward pass
  (weights, optimiser and loss stay fp32). Fast where the CPU has avx512_bf16 / AMX.
* ``center_token_only`` (Transformer): the last encoder layer computes queries, attention and
  feed-forward for the centre token only -- the same function of the weights, fewer FLOPs.
* one run per core: :func:`rugbot.runs.run_many` with ``workers`` > 1.
"""
from __future__ import annotations

import contextlib
import io
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from rugbot import metrics
from rugbot.taxonomy import N_CLASSES
from rugbot.windows import Windows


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


def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 arithmetic (avx512_bf16 or AMX), where bf16 autocast pays."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


@dataclass
class TrainConfig:
    """The engine's knobs (a subset of ``params.train``)."""

    batch_size: int = 512
    lr: float = 1e-3
    epochs: int = 12
    precision: str = "fp32"
    threads: int | None = None
    eval_batch_size: int = 8192

    @classmethod
    def from_params(cls, tp) -> "TrainConfig":
        return cls(batch_size=tp.batch_size, lr=tp.lr, epochs=tp.epochs, precision=tp.precision,
                   threads=tp.threads, eval_batch_size=tp.eval_batch_size)


@dataclass
class History:
    loss: list[float] = field(default_factory=list)      # mean training loss per epoch
    val_f1: list[float] = field(default_factory=list)    # validation macro-F1 after each epoch
    epoch_s: list[float] = field(default_factory=list)   # wall seconds per epoch
    windows_per_s: float = 0.0


def _autocast(precision: str):
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def set_threads(threads: int | None) -> int:
    n = threads or os.cpu_count() or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


@torch.inference_mode()
def predict_logits(module: nn.Module, windows: Windows, batch_size: int = 8192, precision: str = "fp32") -> np.ndarray:
    """(n, C) logits of every window, in large batches, gathered by index."""
    module.eval()
    x = torch.from_numpy(windows.features)
    idx = torch.from_numpy(windows.index)
    out = []
    with _autocast(precision):
        for b in range(0, len(idx), batch_size):
            out.append(module(x[idx[b:b + batch_size]]).float())
    return torch.cat(out).numpy() if out else np.zeros((0, N_CLASSES), np.float32)


def fit(module: nn.Module, windows: Windows, y: np.ndarray, cfg: TrainConfig, seed: int = 0,
        val: tuple[Windows, np.ndarray] | None = None, progress: bool = True, desc: str = "train") -> History:
    """Train ``module`` in place on ``windows`` / ``y`` with weighted cross-entropy (eq. 2)."""
    set_threads(cfg.threads)
    if cfg.precision == "bf16" and not cpu_has_bf16():
        warnings.warn("train.precision=bf16 on a CPU without avx512_bf16/AMX: autocast emulates bf16 and may be slower than fp32")
    torch.manual_seed(seed)
    w = torch.from_numpy(class_weights(y))
    x = torch.from_numpy(windows.features)          # (n_frames, F), shared, never copied
    idx = torch.from_numpy(windows.index)            # (n, W)
    yt = torch.from_numpy(np.array(y, dtype=np.int64))   # a copy: pandas arrays may be read-only
    n = len(idx)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    n_batches = (n + cfg.batch_size - 1) // cfg.batch_size
    hist = History()
    bar = tqdm(total=cfg.epochs * n_batches, desc=desc, unit="batch", disable=not progress, leave=False)
    t_all = time.perf_counter()
    for epoch in range(cfg.epochs):
        module.train()
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        total = torch.zeros(())
        for b in range(0, n, cfg.batch_size):
            rows = perm[b:b + cfg.batch_size]
            xb, yb = x[idx[rows]], yt[rows]            # (B, W, F), (B,)
            with _autocast(cfg.precision):
                logits = module(xb)                     # (B, C)
            nll = F.cross_entropy(logits.float(), yb, reduction="none")
            loss = (w[yb] * nll).sum() / len(yb)        # eq. 2: (1/N) sum_i w_{y_i} (-log p)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach() * len(yb)
            bar.update(1)
        hist.loss.append(float(total) / n)
        hist.epoch_s.append(time.perf_counter() - t0)
        if val is not None and len(val[0]):
            pv = predict_logits(module, val[0], cfg.eval_batch_size).argmax(1)
            hist.val_f1.append(metrics.macro_f1(val[1], pv))
        bar.set_postfix(epoch=f"{epoch + 1}/{cfg.epochs}", loss=f"{hist.loss[-1]:.4f}",
                        **({"val_f1": f"{hist.val_f1[-1]:.3f}"} if hist.val_f1 else {}))
    bar.close()
    hist.windows_per_s = cfg.epochs * n / max(time.perf_counter() - t_all, 1e-9)
    module.eval()
    return hist


class TorchClassifier:
    """The scikit-learn surface over a torch module: ``fit`` / ``predict`` / ``predict_proba``.

    Subclasses implement :meth:`build` (the ``nn.Module`` for ``n_features``) and keep their
    hyper-parameters in ``__init__``.
    """

    def __init__(self, train: TrainConfig | None = None, seed: int = 0, progress: bool = True):
        self.train = train or TrainConfig()
        self.seed = seed
        self.progress = progress
        self.module: nn.Module | None = None
        self.history: History | None = None

    def build(self, n_features: int) -> nn.Module:  # pragma: no cover - abstract
        raise NotImplementedError

    def fit(self, windows: Windows, y, val: tuple[Windows, np.ndarray] | None = None) -> "TorchClassifier":
        torch.manual_seed(self.seed)
        self.module = self.build(windows.n_features)
        self.history = fit(self.module, windows, np.asarray(y), self.train, self.seed, val=val,
                           progress=self.progress, desc=type(self).__name__)
        return self

    def predict_proba(self, windows: Windows) -> np.ndarray:
        logits = predict_logits(self.module, windows, self.train.eval_batch_size)
        return torch.softmax(torch.from_numpy(logits), 1).numpy()

    def predict(self, windows: Windows) -> np.ndarray:
        return predict_logits(self.module, windows, self.train.eval_batch_size).argmax(1)

    # weights as bytes (the run store keeps them)
    def state_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save(self.module.state_dict(), buf)
        return buf.getvalue()

    def load_state_bytes(self, blob: bytes, n_features: int) -> "TorchClassifier":
        self.module = self.build(n_features)
        self.module.load_state_dict(torch.load(io.BytesIO(blob), weights_only=True))
        self.module.eval()
        return self
