"""Dropout with other masks (named speed options of the Transformer, ``train.dropout_masks``).

The paper's path is ``nn.Dropout`` (``torch``). Both options draw the same Bernoulli(1 - p) keep
decisions from other random bits, so the distribution is the paper's and the draw is not:

* ``packed``: :class:`PackedDropout`, the keep mask from random bits packed four to an int64
  (15 bits a decision) instead of one float per element;
* ``fused``: :class:`FusedDropout`, decisions of 16 bits each from SplitMix64 (keyed by a seed
  drawn from torch's generator) drawn and applied in one C pass (``rugbot/native/dropout.c``),
  with the residual add and the ReLU fused in, and recomputed in backward from the seed instead
  of stored.

:func:`use_packed_dropout` swaps every ``nn.Dropout`` of a module for one of them;
:func:`dropout_add` and :func:`relu_dropout` are the fused passes the encoder layer calls (plain
``x + drop(f)`` and ``drop(relu(h))`` with any other dropout).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rugbot import native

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
    for a seed; one draw serves four decisions where ``bernoulli_`` draws one float each.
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


def fused_args(x: torch.Tensor, p: float | None):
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
        suf, seed, th, scale = fused_args(x, p)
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
        suf, seed, th, scale = fused_args(f, p)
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
        suf, seed, th, scale = fused_args(h, p)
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
