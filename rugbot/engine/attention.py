"""The attention cores of the Transformer's named speed options (``train.attention``); ``sdpa``,
the paper's, is ``F.scaled_dot_product_attention`` in :mod:`rugbot.models.transformer`.

Each computes ``dropout(softmax(q k^T / sqrt(d_h))) v`` for every head from an encoder layer's
packed in-projection ``layer.qkv``, with dropout ``layer.attn_drop.p`` on the probabilities
(SDPA's math), and returns the heads merged, (B, T, d) -- or (B, 1, d) for the centre query only
(``center``, the ``center_token_only`` option):

* :func:`matmul` -- two batched matmuls, the heads split and merged by one block copy each way
  (:class:`_SplitHeads`, :class:`_MergeHeads`), the scores laid out key-major (T_k, B*h, T_q) so
  the softmax runs over a leading, contiguous dimension (PyTorch's CPU softmax over a last
  dimension of 11 is much slower); with the centre query only, the two products' gradients are
  outer products, computed as broadcast multiplies (:class:`_Bmm`). Its probabilities' dropout
  is ``layer.attn_drop``, so packed or fused masks reach it too.
* :func:`fused` -- the whole core in one C pass forward and one backward
  (:class:`_FusedAttention`, ``rugbot/native/attention.c``), read from and written to the
  projections' own layouts; its dropout decisions are drawn as the fused dropout masks'.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from rugbot import native
from rugbot.engine.dropout import fused_args
from rugbot.params import FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM


def matmul(layer, x: torch.Tensor, center: int | None) -> torch.Tensor:
    """The core as two batched matmuls over key-major scores: (B, T, d) -> (B, T|1, d)."""
    B, T, d = x.shape
    h, dh = layer.heads, d // layer.heads
    W, b = layer.qkv.weight, layer.qkv.bias
    if center is None:
        q, k, v = _SplitHeads.apply(layer.qkv(x), 3, h)
    else:                                                     # centre query only
        q = F.linear(x[:, center:center + 1], W[:d], b[:d]).view(B, 1, h, dh).transpose(1, 2).reshape(B * h, 1, dh)
        k, v = _SplitHeads.apply(F.linear(x, W[d:], b[d:]), 2, h)
    bmm = torch.bmm if center is None else _Bmm.apply         # Tq = 1: outer-product gradients
    s = bmm(k, q.transpose(1, 2)).mul_(1.0 / math.sqrt(dh))   # (BH, Tk, Tq)
    s = s.transpose(0, 1).contiguous()                        # (Tk, BH, Tq): keys leading
    p = torch.softmax(s, dim=0, dtype=torch.float32).to(q.dtype)
    p = layer.attn_drop(p)
    a = bmm(p.permute(1, 2, 0), v)                            # (BH, Tq, dh)
    return _MergeHeads.apply(a, h)                            # (B, Tq, d)


def fused(layer, x: torch.Tensor, center: int | None) -> torch.Tensor:
    """The core in one C pass per direction: (B, T, d) -> (B, T|1, d)."""
    d = x.shape[2]
    p = layer.attn_drop.p if layer.training else 0.0
    grad = torch.is_grad_enabled()                  # evaluation keeps no probabilities for a backward
    if center is None:
        return _FusedAttention.apply(layer.qkv(x), None, layer.heads, p, grad)
    W, b = layer.qkv.weight, layer.qkv.bias
    q = F.linear(x[:, center:center + 1], W[:d], b[:d])                    # (B, 1, d)
    return _FusedAttention.apply(q, F.linear(x, W[d:], b[d:]), layer.heads, p, grad)


CORES = {"matmul": matmul, "fused": fused}


class _FusedAttention(torch.autograd.Function):
    """``dropout(softmax(q k^T / sqrt(dh))) v`` for every head, with SDPA's math and dropout on the
    probabilities, in C (``rugbot/native/attention.c``): from the packed in-projection (B, T, 3d)
    (``kv`` None) or a query (B, Tq, d) and a key-value projection (B, T, 2d), to the merged
    (B, Tq, d) output; the backward writes the gradients straight into those layouts. Dropout
    decisions are SplitMix64 bits from a seed drawn from torch's generator, as the fused dropout
    masks (recomputed in backward, not stored); the probabilities (B, h, Tq, T) are kept in fp32."""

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
        suf, seed, thresh, dscale = fused_args(q, p) if p > 0.0 else (fused_args(q, None), 0, 1 << 16, 1.0)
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
    the result is bitwise autograd's (tests check it), without a batched matmul over a dimension of 1."""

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
    projection's layout; here the backward writes each gradient straight into that layout."""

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
