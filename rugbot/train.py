"""The training engine shared by the three networks (paper §2.4).

Weighted cross-entropy (eq. 2) with w_c proportional to 1 / training frequency, Adam
(lr 1e-3), batch 512, 12 epochs -- all from ``params.train``. Deterministic for a given seed
on CPU (and a given thread count): the seed fixes the initial weights, dropout and the batch
order. One progress bar per run, advancing per batch, showing the epoch and its loss; the
per-epoch loss curve, validation macro-F1 and the wall time are recorded.

Why it is fast on the faithful path: windows are gathered by index from one contiguous
feature tensor per batch (no DataLoader, no per-sample Python), evaluation runs under
``torch.inference_mode`` in large batches. Named faster options, off by default (each one's
F1 parity: ``benchmarks/train_throughput.py`` on small data, ``benchmarks/precision_parity.py``
at a profile's scale):

* ``precision="bf16"``: ``torch.autocast("cpu", torch.bfloat16)`` for the forward pass
  (weights, optimiser and loss stay fp32). Fast where the CPU has avx512_bf16 / AMX.
* ``precision="bf16_master"``: the forward pass runs on bf16 copies of the fp32 master weights,
  cast once a step (``torch.func.functional_call``); gradients flow back through the casts to
  the fp32 weights, which Adam updates. Profile that motivated it (one bf16-autocast Transformer
  step, batch 512, one thread): autocast's per-op casts were 246 ``aten::copy_`` calls a step,
  17.6 % of its time.
* ``precision="auto"``: ``bf16_master`` where the CPU has native bf16, ``fp32`` where it would
  be emulated (half the speed there), CUDA bf16 autocast on a GPU (:func:`resolve_precision`).
  The run's key holds the resolved precision, so the two never stand in for each other.
* ``dropout_masks="packed"`` (Transformer): :class:`PackedDropout`, the same Bernoulli(1 - p)
  keep mask drawn from random bits packed four to an int64 (15 bits a decision) instead of one
  float per element. Same profile: ``aten::bernoulli_`` was 22 % of the step.
* ``dropout_masks="fused"`` (Transformer): :class:`FusedDropout`, the same Bernoulli(1 - p)
  decisions (16 bits each from SplitMix64, keyed by a seed drawn from torch's generator) drawn and
  applied in one C pass (:mod:`rugbot.native`), with the residual add and the ReLU fused in, and
  recomputed in backward from the seed instead of stored. Profile that motivated it (the paper
  profile's step with packed masks, one thread, batch 512, 68 ms of profiled self time): the
  masks' ``random_`` and integer passes were 7.7 ms, the ``mul`` / ``mul_`` / ``addcmul`` calls
  applying them 7.3 ms; fused, the step is 52-55 ms (timed, Intel AMX host).
  Without a C compiler :func:`engine_options` warns once and resolves it to ``packed``.
* ``attention="matmul"`` (Transformer, in :mod:`rugbot.models.transformer`): attention as two
  batched matmuls with the softmax over keys in a key-major layout; at T = 11 PyTorch's CPU
  softmax over a last dimension of 11 is ~20x slower than over a contiguous leading one.
* ``attention="fused"`` (Transformer): the same function, its whole core (scores, softmax, the
  probabilities' dropout, the weighted values) in one C pass forward and one backward, read from
  and written to the projections' own layouts (``rugbot/native/attention.c``); its dropout
  decisions are drawn as ``dropout_masks="fused"``'s. Profile that motivated it (fp32, one
  thread, Intel Xeon without AMX): with ``matmul`` the core -- head split and merge copies, bmm of
  11 x 32 by 32 x 11 matrices at ~4 GFLOP/s, softmax, dropout -- was 40 % of the step. Without a
  C compiler it resolves to ``matmul`` with a warning.
* ``center_token_only`` (Transformer): the last encoder layer computes queries, attention and
  feed-forward for the centre token only -- the same function of the weights, fewer FLOPs.
* ``lstm_kernel="fused"`` (LSTM, in :mod:`rugbot.models.lstm`): each layer's input and
  weight-gradient products as one matmul over all frames and the cells in C; the same function
  (no dropout, so the same numbers to float rounding). Profile that motivated it: PyTorch's
  oneDNN LSTM ran at about half this CPU's matmul rate (fp32, no AMX). Without a C compiler it
  resolves to ``torch`` with a warning.
* one run per core: :func:`rugbot.runs.run_many` with ``workers`` > 1.

Named stabilising options (``weights``; issue: the real-domain F1 swings by +-0.1 from epoch to
epoch while the training loss falls steadily, so the last epoch is a draw from that swing and
two machines whose kernels round differently end on different draws):

* ``weights="last"``: the last epoch's weights (the paper's).
* ``weights="best_val"``: the epoch with the best validation macro-F1 (real val clips).
* ``weights="swa"``: the mean of the weights at the end of the last ``swa_epochs`` epochs
  (stochastic weight averaging over epoch ends, as ``torch.optim.swa_utils.AveragedModel``
  with equal weights).
* ``weights="ema"``: an exponential moving average of the weights after every step, with a
  horizon of ``ema_epochs`` epochs.

None of them changes the training trajectory: :class:`Candidates` follows it from the side,
and every run records each option's validation and test macro-F1 in its history, so one run
shows all four (the test numbers are for the report; an option is chosen on validation only).
BatchNorm's running statistics are averaged with the weights.

``device``: ``auto`` trains on CUDA when torch sees a GPU, else on the CPU. On CUDA the CPU
tricks are left out (:func:`engine_options`): bf16 becomes CUDA autocast, dropout and attention
are PyTorch's own (SDPA), which are the fast paths there.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from rugbot import metrics, native
from rugbot.params import TrainParams
from rugbot.progress import bar as progress_bar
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


@lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 arithmetic (avx512_bf16 or AMX), where bf16 autocast pays
    (read once: ``precision: auto`` asks for every run spec)."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


_P = TrainParams()   # the defaults live in rugbot/params.py (one place)
WEIGHTS = ("last", "best_val", "swa", "ema")   # train.weights: which weights a run keeps


@dataclass
class TrainConfig:
    """The engine's knobs (a subset of ``params.train``; ``device`` resolved)."""

    batch_size: int = _P.batch_size
    lr: float = _P.lr
    epochs: int = _P.epochs
    precision: str = _P.precision
    dropout_masks: str = _P.dropout_masks
    attention: str = _P.attention
    lstm_kernel: str = _P.lstm_kernel
    device: str = "cpu"              # resolved: TrainConfig.from_params resolves params' "auto"
    weights: str = _P.weights
    swa_epochs: int = _P.swa_epochs
    ema_epochs: float = _P.ema_epochs
    threads: int | None = _P.threads
    eval_batch_size: int = _P.eval_batch_size

    def __post_init__(self):
        if self.weights not in WEIGHTS:
            raise ValueError(f"train.weights: {self.weights!r} is not one of {', '.join(WEIGHTS)}")

    @classmethod
    def from_params(cls, tp) -> "TrainConfig":
        return cls(batch_size=tp.batch_size, lr=tp.lr, epochs=tp.epochs, precision=tp.precision,
                   dropout_masks=tp.dropout_masks, attention=tp.attention, lstm_kernel=tp.lstm_kernel,
                   device=resolve_device(tp.device),
                   weights=tp.weights, swa_epochs=tp.swa_epochs, ema_epochs=tp.ema_epochs,
                   threads=tp.threads, eval_batch_size=tp.eval_batch_size)


def resolve_device(device: str, cuda_available: bool | None = None) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is refused."""
    if device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"train.device: {device!r} is not one of auto, cpu, cuda")
    have = torch.cuda.is_available() if cuda_available is None else cuda_available
    if device == "cuda" and not have:
        raise ValueError("train.device: cuda, but torch sees no CUDA device (use auto or cpu)")
    return ("cuda" if have else "cpu") if device == "auto" else device


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` -> the fastest precision with F1 parity on ``device``: CUDA bf16 autocast on a GPU,
    ``bf16_master`` on a CPU with native bf16 (avx512_bf16 / AMX), else ``fp32``. Why: without
    native bf16 the CPU emulates it, and the paper profile's Transformer step ran at half the speed
    of fp32 (benchmarks/train_throughput.py, 2 cores, Intel Xeon without AMX: "fast" bf16_master
    1,896 windows/s one run per core, the same path in fp32 4,003)."""
    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16"
    return "bf16_master" if cpu_has_bf16() else "fp32"


def engine_options(precision: str, dropout_masks: str, attention: str, device: str,
                   lstm_kernel: str = "torch") -> dict:
    """The options a run actually uses on ``device``: ``precision: auto`` resolved
    (:func:`resolve_precision`); on CUDA the CPU-only tricks are left out (bf16_master -> CUDA bf16
    autocast, torch dropout, SDPA attention, torch's LSTM); without the C kernels, fused dropout
    masks become packed ones, fused attention the matmul one and the fused LSTM torch's (with a warning)."""
    precision = resolve_precision(precision, device)
    if device == "cuda":
        return {"precision": "fp32" if precision == "fp32" else "bf16", "dropout_masks": "torch",
                "attention": "sdpa", "lstm_kernel": "torch", "device": "cuda"}
    if dropout_masks == "fused" and not native.available():
        _warn_once(f"train.dropout_masks=fused: {native.why_unavailable()}; using packed (the same distribution, "
                   "a different draw)")
        dropout_masks = "packed"
    if attention == "fused" and not native.available():
        _warn_once(f"train.attention=fused: {native.why_unavailable()}; using matmul (the same function, "
                   "a different dropout draw)")
        attention = "matmul"
    if lstm_kernel == "fused" and not native.available():
        _warn_once(f"train.lstm_kernel=fused: {native.why_unavailable()}; using torch's LSTM (the same function)")
        lstm_kernel = "torch"
    return {"precision": precision, "dropout_masks": dropout_masks, "attention": attention,
            "lstm_kernel": lstm_kernel, "device": device}


_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, stacklevel=3)


# ------------------------------------------------------------------------------------------
# Packed-bit dropout
# ------------------------------------------------------------------------------------------
_BF16_ONE = 0x3F80          # bit pattern of 1.0 in bfloat16


def packed_keep_mask(shape, p: float, dtype: torch.dtype = torch.float32,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """A Bernoulli(1 - p) keep mask of 0 / 1 in ``dtype``, from random bits packed four to an int64.

    Each decision reads 15 random bits: keep when the 15-bit integer is below round((1-p) 2^15),
    so the keep rate is (1-p) to within 2^-16 (p = 0.1: 0.899994; torch's float Bernoulli is
    exact to 2^-24). The int64 draws come from the torch generator, so the mask is deterministic
    for a seed. 4.3 ns per 64 bits on one core vs ~6 ns per element for ``bernoulli_``.
    """
    n = math.prod(shape)
    bits = torch.randint(-2 ** 63, 2 ** 63 - 1, ((n + 3) // 4,), dtype=torch.int64, generator=generator)
    k = bits.view(torch.int16)[:n] >> 1               # uniform on [-2^14, 2^14)
    k -= round((1.0 - p) * 32768) - 16384             # < 0 <=> keep (no overflow in int16)
    k >>= 15                                          # -1 keep, 0 drop
    if dtype == torch.bfloat16:
        k &= _BF16_ONE                                # 1.0 or 0.0 as bf16 bits: no conversion pass
        return k.view(torch.bfloat16).view(shape)
    return k.neg_().to(dtype).view(shape)


class _PackedDropoutFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, p):
        m = packed_keep_mask(x.shape, p, x.dtype)
        ctx.save_for_backward(m)
        ctx.scale = 1.0 / (1.0 - p)
        return (x * m).mul_(ctx.scale)

    @staticmethod
    def backward(ctx, g):
        (m,) = ctx.saved_tensors
        return (g * m).mul_(ctx.scale), None


class PackedDropout(nn.Module):
    """``nn.Dropout`` with masks from :func:`packed_keep_mask` (the same distribution, fewer random draws)."""

    def __init__(self, p: float = 0.5):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        return _PackedDropoutFn.apply(x, self.p)

    def add(self, x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """``x + self(f)`` in one pass (training, p > 0; :func:`dropout_add` checks)."""
        return _PackedDropoutAddFn.apply(x, f, self.p)

    def relu(self, h: torch.Tensor) -> torch.Tensor:
        """``self(relu(h))`` in one pass (training, p > 0; :func:`relu_dropout` checks)."""
        return _PackedReluDropoutFn.apply(h, self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}, masks=packed"


class _PackedDropoutAddFn(torch.autograd.Function):
    """x + dropout(f) in one pass forward (addcmul), the mask kept for backward."""

    @staticmethod
    def forward(ctx, x, f, p):
        m = packed_keep_mask(f.shape, p, f.dtype)
        ctx.save_for_backward(m)
        ctx.scale = 1.0 / (1.0 - p)
        return torch.addcmul(x, f, m, value=ctx.scale)

    @staticmethod
    def backward(ctx, g):
        (m,) = ctx.saved_tensors
        return g, (g * m).mul_(ctx.scale), None


class _PackedReluDropoutFn(torch.autograd.Function):
    """dropout(relu(h)) = relu(h * m) / (1 - p): only the output is kept, since y > 0 exactly where
    h > 0 and the mask keeps, so the gradient is g / (1 - p) where y > 0."""

    @staticmethod
    def forward(ctx, h, p):
        scale = 1.0 / (1.0 - p)
        y = (h * packed_keep_mask(h.shape, p, h.dtype)).clamp_min_(0.0).mul_(scale)
        ctx.save_for_backward(y)
        ctx.scale = scale
        return y

    @staticmethod
    def backward(ctx, g):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(g, y, 0.0).mul_(ctx.scale), None


def dropout_add(x: torch.Tensor, f: torch.Tensor, drop: nn.Module) -> torch.Tensor:
    """``x + drop(f)``; in one pass when ``drop`` is a training :class:`PackedDropout` (or
    :class:`FusedDropout`), else exactly that."""
    if isinstance(drop, PackedDropout) and drop.training and drop.p > 0:
        return drop.add(x, f)
    return x + drop(f)


def relu_dropout(h: torch.Tensor, drop: nn.Module) -> torch.Tensor:
    """``drop(relu(h))``; in one pass when ``drop`` is a training :class:`PackedDropout` (or
    :class:`FusedDropout`), else exactly that."""
    if isinstance(drop, PackedDropout) and drop.training and drop.p > 0:
        return drop.relu(h)
    return drop(F.relu(h))


# ------------------------------------------------------------------------------------------
# Fused dropout: the mask drawn, applied and recomputed inside one C pass (rugbot/native)
# ------------------------------------------------------------------------------------------
_NATIVE_SUFFIX = {torch.float32: "f32", torch.bfloat16: "bf16"}


def _keep_threshold(p: float) -> int:
    """A decision keeps when its 16 random bits are below this (keep rate 1 - p within 2^-17)."""
    return round((1.0 - p) * 65536)


def _fused_args(x: torch.Tensor, p: float | None):
    """(kernel suffix, seed, threshold, scale) for one fused dropout call on ``x``. The seed is
    drawn from torch's generator, so the masks are deterministic for a ``torch.manual_seed``.
    With ``p`` None only the suffix (no draw)."""
    if x.device.type != "cpu" or x.dtype not in _NATIVE_SUFFIX:
        raise ValueError(f"the fused C kernels: CPU float32/bfloat16 tensors only, got {x.dtype} on {x.device}")
    if p is None:
        return _NATIVE_SUFFIX[x.dtype]
    seed = int(torch.randint(-2 ** 63, 2 ** 63 - 1, (), dtype=torch.int64)) & (2 ** 64 - 1)
    return _NATIVE_SUFFIX[x.dtype], seed, _keep_threshold(p), 1.0 / (1.0 - p)


def _kernel(name: str, suf: str, *tensors: torch.Tensor, args=()) -> torch.Tensor:
    """Run ``rb_<name>_<suf>`` on contiguous ``tensors`` into a fresh output shaped as the first
    (every fused kernel takes its inputs, the output, the length, then scalars)."""
    ts = [t.contiguous() for t in tensors]
    out = torch.empty_like(ts[0])
    getattr(native.library(), f"rb_{name}_{suf}")(*(t.data_ptr() for t in ts), out.data_ptr(), ts[0].numel(), *args)
    return out


def fused_keep_mask(n: int, p: float, seed: int) -> torch.Tensor:
    """The (n,) bool keep mask the fused kernels apply for ``seed`` (what one call drops)."""
    m = torch.empty(n, dtype=torch.uint8)
    native.library().rb_keep_mask(m.data_ptr(), n, seed, _keep_threshold(p))
    return m.bool()


class _FusedDropoutFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, p):
        suf, seed, th, scale = _fused_args(x, p)
        ctx.args = (suf, seed, th, scale)
        return _kernel("dropout", suf, x, args=(seed, th, scale))

    @staticmethod
    def backward(ctx, g):
        suf, *args = ctx.args              # the same kernel, the same seed: the forward's mask
        return _kernel("dropout", suf, g, args=args), None


class _FusedDropoutAddFn(torch.autograd.Function):
    """x + dropout(f) in one pass; backward: g and dropout(g) with the same mask."""

    @staticmethod
    def forward(ctx, x, f, p):
        suf, seed, th, scale = _fused_args(f, p)
        ctx.args = (suf, seed, th, scale)
        return _kernel("dropout_add", suf, x, f, args=(seed, th, scale))

    @staticmethod
    def backward(ctx, g):
        suf, *args = ctx.args
        return g, _kernel("dropout", suf, g, args=args), None


class _FusedReluDropoutFn(torch.autograd.Function):
    """dropout(relu(h)) in one pass; only the output is kept (y > 0 exactly where h > 0 and kept)."""

    @staticmethod
    def forward(ctx, h, p):
        suf, seed, th, scale = _fused_args(h, p)
        y = _kernel("relu_dropout", suf, h, args=(seed, th, scale))
        ctx.save_for_backward(y)
        ctx.args = (suf, scale)
        return y

    @staticmethod
    def backward(ctx, g):
        (y,) = ctx.saved_tensors
        suf, scale = ctx.args
        return _kernel("relu_dropout_bwd", suf, g, y, args=(scale,)), None


class FusedDropout(PackedDropout):
    """``nn.Dropout`` whose mask is drawn, applied and (in backward) recomputed in one C pass:
    Bernoulli(1 - p) keep decisions from SplitMix64 (rugbot/native/dropout.c), 16 bits each, so
    the keep rate is (1 - p) to within 2^-17. No mask is stored."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        return _FusedDropoutFn.apply(x, self.p)

    def add(self, x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        if x.shape == f.shape and x.dtype == f.dtype:
            return _FusedDropoutAddFn.apply(x, f, self.p)
        return x + self(f)                          # broadcasting or mixed dtypes: unfused

    def relu(self, h: torch.Tensor) -> torch.Tensor:
        return _FusedReluDropoutFn.apply(h, self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}, masks=fused"


def use_packed_dropout(module: nn.Module, fused: bool = False) -> int:
    """Replace every ``nn.Dropout`` inside ``module`` with a :class:`PackedDropout` (or, with
    ``fused``, a :class:`FusedDropout`) of the same p (in place)."""
    cls = FusedDropout if fused else PackedDropout
    n = 0
    for parent in module.modules():
        for name, child in list(parent.named_children()):
            if type(child) is nn.Dropout:
                setattr(parent, name, cls(child.p))
                n += 1
    return n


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
    # each weights option's {"val_f1", "test_f1", "epoch"} (epoch: the one best_val picked)
    candidates: dict = field(default_factory=dict)


class Candidates:
    """The weights each ``train.weights`` option would keep, followed beside the training
    trajectory, which it never changes (it only reads the weights).

    * ``last``: the module itself;
    * ``best_val``: a copy of the weights at the epoch end with the highest validation macro-F1
      (the first such epoch on ties);
    * ``swa``: the running mean of the weights at the end of each of the last ``swa_epochs`` epochs;
    * ``ema``: after every optimiser step ``e <- e + (1 - d) (w - e)`` with
      ``d = 1 - 1 / (ema_epochs * batches_per_epoch)``, started from the initial weights.

    Floating-point entries of the state dict (weights and BatchNorm running statistics) are
    averaged; integer ones (BatchNorm's batch counter) come from the last epoch.
    """

    def __init__(self, module: nn.Module, epochs: int, batches_per_epoch: int, swa_epochs: int, ema_epochs: float):
        self.module = module
        self.state = module.state_dict()                  # detached views of the live tensors
        self.floats = [k for k, v in self.state.items() if v.is_floating_point()]
        self._live = [self.state[k] for k in self.floats]
        self.ema = [v.detach().clone() for v in self._live]
        self.decay = 1.0 - 1.0 / max(ema_epochs * batches_per_epoch, 1.0)
        self.swa_from = max(epochs - swa_epochs, 0)       # 0-based first epoch whose end is averaged
        self.swa_sum: list[torch.Tensor] | None = None
        self.swa_n = 0
        self.best: dict | None = None
        self.best_f1, self.best_epoch = -math.inf, -1

    @torch.no_grad()
    def step(self) -> None:
        """After an optimiser step: move the moving average."""
        torch._foreach_lerp_(self.ema, self._live, 1.0 - self.decay)

    @torch.no_grad()
    def epoch_end(self, epoch: int, val_f1: float | None) -> None:
        if epoch >= self.swa_from:
            if self.swa_sum is None:
                self.swa_sum = [v.detach().clone().double() for v in self._live]
            else:
                torch._foreach_add_(self.swa_sum, [v.double() for v in self._live])
            self.swa_n += 1
        if val_f1 is not None and val_f1 > self.best_f1:
            self.best_f1, self.best_epoch = val_f1, epoch
            self.best = {k: v.detach().clone() for k, v in self.state.items()}

    def weights(self, name: str) -> dict:
        """The state dict option ``name`` keeps (copies; the module is not changed)."""
        cur = {k: v.detach().clone() for k, v in self.state.items()}
        if name == "last":
            return cur
        if name == "best_val":
            if self.best is None:
                raise ValueError("train.weights=best_val needs validation data (none was given to fit)")
            return {k: v.clone() for k, v in self.best.items()}
        if name == "swa":
            avg = [(t / self.swa_n).to(v.dtype) for t, v in zip(self.swa_sum, self._live)]
        elif name == "ema":
            avg = [t.clone() for t in self.ema]
        else:
            raise ValueError(f"train.weights: {name!r} is not one of {', '.join(WEIGHTS)}")
        return cur | dict(zip(self.floats, avg))


def _autocast(precision: str, device: str = "cpu"):
    if precision == "bf16":
        return torch.autocast(device, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _forward_fn(module: nn.Module, precision: str, device: str):
    """The training forward pass for ``precision``: plain, per-op autocast, or bf16 master weights."""
    if precision == "bf16_master":
        # BatchNorm keeps fp32 weights: its running statistics are fp32 buffers updated in place,
        # and the CPU kernel takes bf16 input with fp32 parameters
        keep = {f"{n}.{pn}" if n else pn for n, m in module.named_modules()
                if isinstance(m, nn.modules.batchnorm._BatchNorm) for pn, _ in m.named_parameters(recurse=False)}
        params = {n: p for n, p in module.named_parameters() if n not in keep}

        def forward(xb):
            # one cast per weight per step; autograd carries the gradient back to the fp32 master
            low = {n: p.to(torch.bfloat16) for n, p in params.items()}
            return functional_call(module, low, (xb.to(torch.bfloat16),), strict=False)
        return forward

    def forward(xb):
        with _autocast(precision, device):
            return module(xb)
    return forward


def set_threads(threads: int | None) -> int:
    n = threads or os.cpu_count() or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


@torch.inference_mode()
def predict_logits(module: nn.Module, windows: Windows, batch_size: int = _P.eval_batch_size,
                   precision: str = "fp32") -> np.ndarray:
    """(n, C) logits of every window, in large batches, gathered by index."""
    module.eval()
    dev = next(module.parameters()).device
    x = torch.from_numpy(windows.features).to(dev)
    idx = torch.from_numpy(windows.index).to(dev)
    out = []
    with _autocast(precision, dev.type):
        for b in range(0, len(idx), batch_size):
            out.append(module(x[idx[b:b + batch_size]]).float().cpu())
    return torch.cat(out).numpy() if out else np.zeros((0, N_CLASSES), np.float32)


def _f1(module: nn.Module, data: tuple[Windows, np.ndarray] | None, batch_size: int) -> float | None:
    if data is None or not len(data[0]):
        return None
    return metrics.macro_f1(data[1], predict_logits(module, data[0], batch_size).argmax(1))


def fit(module: nn.Module, windows: Windows, y: np.ndarray, cfg: TrainConfig, seed: int = 0,
        val: tuple[Windows, np.ndarray] | None = None, progress: bool = True, desc: str = "train",
        test: tuple[Windows, np.ndarray] | None = None) -> History:
    """Train ``module`` in place on ``windows`` / ``y`` with weighted cross-entropy (eq. 2).

    After each epoch the validation (and, for the report, the test) macro-F1 is recorded; at the
    end the module holds the weights ``cfg.weights`` names (see :class:`Candidates`), and the
    history holds every option's scores."""
    set_threads(cfg.threads)
    opts = engine_options(cfg.precision, cfg.dropout_masks, cfg.attention, cfg.device, cfg.lstm_kernel)
    dev = torch.device(opts["device"])
    if opts["precision"] != "fp32" and dev.type == "cpu" and not cpu_has_bf16():
        warnings.warn(f"train.precision={opts['precision']} on a CPU without avx512_bf16/AMX: bf16 is emulated "
                      "and may be slower than fp32")
    torch.manual_seed(seed)
    if opts["dropout_masks"] in ("packed", "fused"):
        use_packed_dropout(module, fused=opts["dropout_masks"] == "fused")
    module.to(dev)
    w = torch.from_numpy(class_weights(y)).to(dev)
    x = torch.from_numpy(windows.features).to(dev)  # (n_frames, F), shared, never copied on the CPU
    idx = torch.from_numpy(windows.index)            # (n, W)
    yt = torch.from_numpy(np.array(y, dtype=np.int64))   # a copy: pandas arrays may be read-only
    forward = _forward_fn(module, opts["precision"], dev.type)
    n = len(idx)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    n_batches = (n + cfg.batch_size - 1) // cfg.batch_size
    hist = History(weights=cfg.weights)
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

    def __init__(self, train: TrainConfig | None = None, seed: int = 0, progress: bool = True):
        self.train = train or TrainConfig()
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
