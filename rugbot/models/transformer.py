"""Transformer encoder over an 11 x 13 window (paper §2.4), nanoGPT style.

Linear embedding to d_model = 128 (+ sinusoidal positions, Vaswani et al. 2017), two
post-norm encoder layers (4 heads, feed-forward 256, ReLU, dropout -- the same math as
``nn.TransformerEncoderLayer`` with its defaults, checked in the tests), classification from
the centre token (position k), which attends to past and future frames.

``center_token_only`` (a named speed option, not the paper's) computes the last layer for the
centre token only: keys and values still come from every frame, but the centre is the only
query, so the result is the same function of the same weights with ~1/3 fewer FLOPs.

``attention="matmul"`` (a named speed option): the attention core written as two batched
matmuls, scores laid out key-major (T_k, B*heads, T_q) so the softmax runs over a leading,
contiguous dimension. Profile that motivated it (one thread, batch 512, T = 11, 2048 (11, 11)
score matrices): ``softmax(dim=-1)`` 4.5 ms forward, over the leading dimension 0.23 ms. Its
attention-probability dropout is ``self.attn_drop`` (an ``nn.Dropout``), so packed-bit masks
(``rugbot.train.PackedDropout``) reach it too; with SDPA the probabilities use torch's own dropout.
With both options, the centre query's two ``bmm``s take their outer-product gradients as broadcast
multiplies (:class:`_Bmm`), bitwise the same as autograd's (profiled: 16.1 -> 1.1 ms a step).

``attention="fused"`` (a named speed option): the same function, the whole attention core -- scores,
softmax, the probabilities' dropout and the weighted values -- in one C pass forward and one
backward (:class:`_FusedAttention`, ``rugbot/native/attention.c``), with no head split or merge.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rugbot import native
from rugbot.train import TorchClassifier, _fused_args, dropout_add, engine_options, relu_dropout
from rugbot.params import FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM, TrainParams, TransformerParams, WindowParams

_P, _T, _W = TransformerParams(), TrainParams(), WindowParams().width   # the defaults live in rugbot/params.py


class EncoderLayer(nn.Module):
    """Post-norm encoder layer: x = LN1(x + SA(x)); x = LN2(x + FF(x))."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float, attention: str = "sdpa"):
        super().__init__()
        if attention not in ("sdpa", "matmul", "fused"):
            raise ValueError(f"attention: {attention!r} is not one of sdpa, matmul, fused")
        self.heads, self.p, self.attention = heads, dropout, attention
        self.attn_drop = nn.Dropout(dropout)  # the matmul path's dropout on attention probabilities (fused: its p)
        self.qkv = nn.Linear(d, 3 * d)       # packed in-projection, like nn.MultiheadAttention
        self.proj = nn.Linear(d, d)
        self.ff1, self.ff2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, center: int | None = None) -> torch.Tensor:
        B, T, d = x.shape                                         # (B, T, d)
        if self.attention in ("matmul", "fused"):
            core = self._matmul_attention if self.attention == "matmul" else self._fused_attention
            a = core(x, center)                                   # (B, T|1, d)
            if center is not None:
                x = x[:, center:center + 1]
        else:
            h = self.heads
            if center is None:
                q, k, v = self.qkv(x).split(d, dim=2)             # 3 x (B, T, d)
            else:                                                 # centre query only
                q = F.linear(x[:, center:center + 1], self.qkv.weight[:d], self.qkv.bias[:d])  # (B, 1, d)
                k, v = F.linear(x, self.qkv.weight[d:], self.qkv.bias[d:]).split(d, dim=2)     # 2 x (B, T, d)
                x = x[:, center:center + 1]                       # (B, 1, d)
            q, k, v = (t.reshape(B, -1, h, d // h).transpose(1, 2) for t in (q, k, v))  # (B, h, T|1, d/h)
            a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.p if self.training else 0.0)
            a = a.transpose(1, 2).reshape(B, -1, d)               # (B, T|1, d)
        x = self.ln1(dropout_add(x, self.proj(a), self.drop))    # LN1(x + drop(proj(a)))
        x = self.ln2(dropout_add(x, self.ff2(relu_dropout(self.ff1(x), self.drop)), self.drop))
        return x

    def _matmul_attention(self, x: torch.Tensor, center: int | None) -> torch.Tensor:
        """softmax(q k^T / sqrt(d_h)) v with dropout on the probabilities (SDPA's math path), the
        heads split by one permuted copy of the packed projection and the scores laid out key-major;
        heads split and merged by :class:`_SplitHeads` / :class:`_MergeHeads` (block copies in C)."""
        B, T, d = x.shape
        h, dh = self.heads, d // self.heads
        W, b = self.qkv.weight, self.qkv.bias
        if center is None:
            q, k, v = _SplitHeads.apply(self.qkv(x), 3, h)
        else:                                                     # centre query only
            q = F.linear(x[:, center:center + 1], W[:d], b[:d]).view(B, 1, h, dh).transpose(1, 2).reshape(B * h, 1, dh)
            k, v = _SplitHeads.apply(F.linear(x, W[d:], b[d:]), 2, h)
        bmm = torch.bmm if center is None else _Bmm.apply         # Tq = 1: outer-product gradients
        s = bmm(k, q.transpose(1, 2)).mul_(1.0 / math.sqrt(dh))   # (BH, Tk, Tq)
        s = s.transpose(0, 1).contiguous()                          # (Tk, BH, Tq): keys leading
        p = torch.softmax(s, dim=0, dtype=torch.float32).to(q.dtype)
        p = self.attn_drop(p)
        a = bmm(p.permute(1, 2, 0), v)                              # (BH, Tq, dh)
        return _MergeHeads.apply(a, h)                              # (B, Tq, d)


    def _fused_attention(self, x: torch.Tensor, center: int | None) -> torch.Tensor:
        """The same function as :meth:`_matmul_attention`, its core in one C pass per direction
        (:class:`_FusedAttention`), read from and written to the projections' own layouts."""
        d = x.shape[2]
        p = self.attn_drop.p if self.training else 0.0
        grad = torch.is_grad_enabled()                  # evaluation keeps no probabilities for a backward
        if center is None:
            return _FusedAttention.apply(self.qkv(x), None, self.heads, p, grad)
        W, b = self.qkv.weight, self.qkv.bias
        q = F.linear(x[:, center:center + 1], W[:d], b[:d])                    # (B, 1, d)
        return _FusedAttention.apply(q, F.linear(x, W[d:], b[d:]), self.heads, p, grad)


class _FusedAttention(torch.autograd.Function):
    """``dropout(softmax(q k^T / sqrt(dh))) v`` for every head, with SDPA's math and dropout on the
    probabilities, in C (``rugbot/native/attention.c``): from the packed in-projection (B, T, 3d)
    (``kv`` None) or a query (B, Tq, d) and a key-value projection (B, T, 2d), to the merged
    (B, Tq, d) output; the backward writes the gradients straight into those layouts. Dropout
    decisions are SplitMix64 bits from a seed drawn from torch's generator, as the fused dropout
    masks (recomputed in backward, not stored); the probabilities (B, h, Tq, T) are kept in fp32.

    Profile that motivated it (the paper profile's fp32 step, one thread, batch 512, Intel Xeon at
    2.0 GHz without AMX, ``attention="matmul"``): the attention core -- head split and merge copies
    (27.8 ms), ``bmm`` (26.6 ms: (11 x 32) by (32 x 11) products, about 4 GFLOP/s), the key-major
    transpose copies, softmax and the probabilities' dropout -- was 40 % of the step: a step with
    the core replaced by a copy of v ran 124 ms against 202 ms (medians of four blocks of ten)."""

    @staticmethod
    def forward(ctx, q, kv, heads, p, grad=True):
        packed = kv is None
        B, Tq, n = q.shape
        d = n // 3 if packed else n
        src = q if packed else kv
        if not packed and (kv.dtype != q.dtype or kv.shape[0] != B or kv.shape[2] != 2 * d):
            raise ValueError(f"fused attention: kv {tuple(kv.shape)} {kv.dtype} does not match q {tuple(q.shape)} {q.dtype}")
        q, src = q.contiguous(), src.contiguous()
        Tk = src.shape[1]
        # p = 0 (evaluation): no decisions, and no seed drawn from torch's generator
        suf, seed, thresh, dscale = _fused_args(q, p) if p > 0.0 else (_fused_args(q, None), 0, 1 << 16, 1.0)
        out = torch.empty(B, Tq, d, dtype=q.dtype)
        need = grad and any(ctx.needs_input_grad[:2])
        probs = torch.empty(B, heads, Tq, Tk, dtype=torch.float32) if need else None
        ctx.args = (packed, B, Tq, Tk, heads, d, suf, seed, thresh, dscale)
        ptrs = _layout(q, src, packed, d)
        rc = getattr(native.library(), f"rb_attn_fwd_{suf}")(
            *ptrs, out.data_ptr(), probs.data_ptr() if need else None, B, Tq, Tk, heads, d // heads,
            1.0 / math.sqrt(d // heads), seed, thresh, dscale)
        _check(rc, Tk, d // heads)
        if need:
            ctx.save_for_backward(q, src, probs)
        return out

    @staticmethod
    def backward(ctx, g):
        q, src, probs = ctx.saved_tensors
        packed, B, Tq, Tk, heads, d, suf, seed, thresh, dscale = ctx.args
        g = g.contiguous().to(q.dtype)
        gq = torch.empty_like(q)
        gsrc = gq if packed else torch.empty_like(src)
        rc = getattr(native.library(), f"rb_attn_bwd_{suf}")(
            *_layout(q, src, packed, d), probs.data_ptr(), g.data_ptr(), *_layout(gq, gsrc, packed, d)[:3],
            B, Tq, Tk, heads, d // heads, 1.0 / math.sqrt(d // heads), seed, thresh, dscale)
        _check(rc, Tk, d // heads)
        return gq, (None if packed else gsrc), None, None, None


def _check(rc: int, frames: int, head_dim: int) -> None:
    if rc == -2:
        raise ValueError(f"train.attention=fused: {frames} frames, head size {head_dim}: the kernel takes at most "
                         f"{FUSED_MAX_FRAMES} frames and a head size of {FUSED_MAX_HEAD_DIM} (use attention: matmul)")
    if rc:
        raise MemoryError("train.attention=fused: out of memory for the kernel's work space")


def _layout(q: torch.Tensor, src: torch.Tensor, packed: bool, d: int) -> tuple:
    """(q, k, v pointers, q's batch and token strides, kv's batch and token strides), in elements,
    for a packed (B, T, 3d) ``q`` or a query ``q`` with a (B, T, 2d) key-value ``src``."""
    kv, es = (q if packed else src), q.element_size()
    k_ptr = kv.data_ptr() + (d if packed else 0) * es
    v_ptr = k_ptr + d * es
    return (q.data_ptr(), k_ptr, v_ptr, q.stride(0), q.stride(1), kv.stride(0), kv.stride(1))


class _Bmm(torch.autograd.Function):
    """``torch.bmm(a, b)`` whose backward computes a gradient whose inner dimension is 1 as a
    broadcast multiply instead of a bmm over that dimension, and the other as autograd does.

    With the centre query only (Tq = 1), both ``bmm``s of the attention have such a gradient
    (keys: dS (BH, Tk, 1) x q (BH, 1, dh); values: P^T (BH, Tk, 1) x dA (BH, 1, dh)), an outer
    product per head. A product over one term is that one product, rounded once either way, so
    the result is bitwise autograd's (tests check it). Profile that motivated it (the paper
    profile's step in fp32, one thread, batch 512, Intel Xeon without AMX): those two bmm calls
    were 16 ms of a 258 ms step, 6.2 %, the most expensive op of the step; one such bmm alone took
    7.1 ms, the multiply 0.28 ms. Timed in one process, eight alternating blocks of ten steps:
    median 224 ms a step with autograd's bmm, 213 ms with this."""

    @staticmethod
    def forward(ctx, a, b):
        ctx.save_for_backward(a, b)
        return torch.bmm(a, b)

    @staticmethod
    def backward(ctx, g):
        a, b = ctx.saved_tensors
        ga = gb = None
        if ctx.needs_input_grad[0]:                   # g (B, n, m) @ b^T (B, m, k)
            bt = b.transpose(1, 2)
            ga = g * bt if g.shape[2] == 1 else torch.bmm(g, bt)
        if ctx.needs_input_grad[1]:                   # a^T (B, k, n) @ g (B, n, m)
            at = a.transpose(1, 2)
            gb = at * g if g.shape[1] == 1 else torch.bmm(at, g)
        return ga, gb


class _SplitHeads(torch.autograd.Function):
    """(B, T, n d) packed projections -> n tensors (B h, T, d / h), heads leading, in one copy.

    The same as ``view(B, T, n, h, dh).permute(2, 0, 3, 1, 4).reshape(n, B h, T, dh).unbind(0)``,
    whose backward stacks the n gradients (one ``cat``) and then copies them back to the
    projection's layout; here the backward writes each gradient straight into that layout.
    Profile that motivated it (the paper profile's step, one thread, batch 512): the stack was
    2.7 ms and the copy back 2.5 ms of a 67 ms step with packed masks; torch moved these blocks
    at about 2 GB/s (1.4 MB in 0.67 ms)."""

    @staticmethod
    def forward(ctx, qkv, n, h):
        B, T, nd = qkv.shape
        d = nd // n
        ctx.shape, ctx.n, ctx.h = (B, T, nd), n, h
        out = native.contiguous_copy(qkv.view(B, T, n, h, d // h).permute(2, 0, 3, 1, 4))   # (n, B, h, T, dh)
        return tuple(out[i].view(B * h, T, d // h) for i in range(n))

    @staticmethod
    def backward(ctx, *grads):
        B, T, nd = ctx.shape
        n, h = ctx.n, ctx.h
        dh = nd // n // h
        g = next(t for t in grads if t is not None)
        out = torch.empty(B, T, n, h, dh, dtype=g.dtype, device=g.device)
        for i, gi in enumerate(grads):
            if gi is None:
                out[:, :, i].zero_()
            else:                                                 # (B, h, T, dh) into its place
                native.copy_into(out[:, :, i].transpose(1, 2), gi.contiguous().view(B, h, T, dh))
        return out.view(B, T, nd), None, None


class _MergeHeads(torch.autograd.Function):
    """(B h, T, dh) -> (B, T, h dh): ``view(B, h, T, dh).transpose(1, 2).reshape(B, T, d)``, and
    its backward, as one block copy each way (rugbot.native)."""

    @staticmethod
    def forward(ctx, a, h):
        BH, T, dh = a.shape
        ctx.h = h
        return native.contiguous_copy(a.contiguous().view(BH // h, h, T, dh).transpose(1, 2)).view(BH // h, T, h * dh)

    @staticmethod
    def backward(ctx, g):
        B, T, d = g.shape
        h = ctx.h
        return native.contiguous_copy(g.contiguous().view(B, T, h, d // h).transpose(1, 2)).view(B * h, T, d // h), None


def sinusoidal(T: int, d: int) -> torch.Tensor:
    """(T, d) fixed position encoding of Vaswani et al. (2017)."""
    pos = torch.arange(T, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(T, d)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : d // 2]
    return pe


class TransformerNet(nn.Module):
    def __init__(self, n_features: int, width: int, n_classes: int = 7, d_model: int = _P.d_model, layers: int = _P.layers,
                 heads: int = _P.heads, ff: int = _P.ff, dropout: float = _P.dropout, positional: str = _P.positional,
                 center_token_only: bool = False, attention: str = "sdpa"):
        super().__init__()
        if attention == "fused" and (width > FUSED_MAX_FRAMES or d_model // heads > FUSED_MAX_HEAD_DIM):
            raise ValueError(f"train.attention=fused takes windows.width <= {FUSED_MAX_FRAMES} and "
                             f"transformer.d_model / heads <= {FUSED_MAX_HEAD_DIM} (got {width} and "
                             f"{d_model // heads}); use attention: matmul")
        self.k, self.center_token_only = width // 2, center_token_only
        self.embed = nn.Linear(n_features, d_model)
        self.register_buffer("pos", sinusoidal(width, d_model) if positional == "sinusoidal" else torch.zeros(width, d_model))
        self.drop = nn.Dropout(dropout)
        self.layers = nn.ModuleList(EncoderLayer(d_model, heads, ff, dropout, attention) for _ in range(layers))
        self.head = nn.Linear(d_model, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:          # x: (B, W, F)
        x = self.drop(self.embed(x) + self.pos.to(x.dtype))       # (B, W, d); bf16 under bf16_master
        for i, layer in enumerate(self.layers):
            last = i == len(self.layers) - 1
            x = layer(x, center=self.k if (last and self.center_token_only) else None)
        c = 0 if x.shape[1] == 1 else self.k                      # centre token
        return self.head(x[:, c])                                 # (B, C)


class TransformerClassifier(TorchClassifier):
    def __init__(self, width: int = _W, d_model: int = _P.d_model, layers: int = _P.layers, heads: int = _P.heads,
                 ff: int = _P.ff, dropout: float = _P.dropout, positional: str = _P.positional,
                 center_token_only: bool = _T.center_token_only, **kw):
        super().__init__(**kw)
        self.width, self.d_model, self.layers, self.heads, self.ff = width, d_model, layers, heads, ff
        self.dropout, self.positional, self.center_token_only = dropout, positional, center_token_only

    def build(self, n_features: int) -> nn.Module:
        attention = engine_options(self.train.precision, self.train.dropout_masks, self.train.attention,
                                   self.train.device)["attention"]
        return TransformerNet(n_features, self.width, 7, self.d_model, self.layers, self.heads, self.ff,
                              self.dropout, self.positional, self.center_token_only, attention)
