"""The LSTM's named speed option ``train.lstm_kernel: fused``; ``torch`` (``nn.LSTM``, oneDNN on
the CPU) is the paper's.

The same LSTM with the same parameters (``nn.LSTM``'s, so state dicts are interchangeable) in
another order: each layer's input products for all W frames as one matmul, one small matmul per
frame for the recurrence, the cells in C (``rugbot/native/lstm.c``, one call a frame, which also
adds the bias and, in backward, sums its gradient), and in backward the weight gradients as one
matmul over all frames. Why: PyTorch's oneDNN LSTM ran well below this CPU's matmul rate for
these shapes; ``benchmarks/lstm_throughput.py`` measures the two kernels' throughput and F1.
"""
from __future__ import annotations

import torch
from torch import nn

from rugbot import native


def fused_lstm(lstm: nn.LSTM, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``lstm``'s last layer's states for a time-major ``x`` (T, B, F) -> (T, B, hidden), in ``dtype``."""
    h = x.to(dtype).contiguous()
    keep = torch.is_grad_enabled()                 # else (evaluation) no state is kept per frame
    with torch.autocast("cpu", enabled=False):
        for k in range(lstm.num_layers):
            h = _FusedLSTMLayer.apply(h, *(getattr(lstm, f"{n}_l{k}").to(dtype)
                                            for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")), keep)
    return h


class _FusedLSTMLayer(torch.autograd.Function):
    """One LSTM layer over a time-major sequence x (T, B, in) -> h (T, B, H), zero initial state;
    ``keep`` false (evaluation): no backward, so the cell's state is kept for two frames, not all.

    Gate order and equations are PyTorch's ([i f g o]; c = f c' + i g; h = o tanh c). The
    activated gates, c and tanh(c) are kept in fp32 for the backward whatever the dtype
    (fp32 or bf16, the dtype of x and the weights); h and the gradients are in that dtype."""

    @staticmethod
    def forward(ctx, x, w_ih, w_hh, b_ih, b_hh, keep):
        T, B, _ = x.shape
        H = w_hh.shape[1]
        suf = "bf16" if x.dtype == torch.bfloat16 else "f32"
        cell = getattr(native.library(), f"rb_lstm_fwd_{suf}")
        z = torch.mm(x.reshape(T * B, -1), w_ih.t()).view(T, B, 4 * H)   # every frame's input part
        bias = (b_ih.float() + b_hh.float()).contiguous()       # added in the cell (no copy into every row)
        n = T if keep else 1
        a = z if suf == "f32" else torch.empty(n, B, 4 * H)     # activated gates (in place in fp32)
        c = torch.empty(T + 1 if keep else 2, B, H)              # c[t + 1] is step t's cell; c[0] the zero state
        c[0].zero_()
        tc = torch.empty(n, B, H)
        h = torch.empty(T, B, H, dtype=x.dtype)
        w_hh_t = w_hh.t()
        for t in range(T):
            if t:
                z[t].addmm_(h[t - 1], w_hh_t)
            at = a[t] if a is z or keep else a[0]
            cp, cn = (c[t], c[t + 1]) if keep else (c[t % 2], c[(t + 1) % 2])
            cell(z[t].data_ptr(), bias.data_ptr(), at.data_ptr(), cp.data_ptr(), cn.data_ptr(),
                 tc[t if keep else 0].data_ptr(), h[t].data_ptr(), B, H)
        if keep:
            ctx.save_for_backward(x, w_ih, w_hh, a, c, tc, h)
        return h

    @staticmethod
    def backward(ctx, dh):
        x, w_ih, w_hh, a, c, tc, h = ctx.saved_tensors
        T, B, H = h.shape
        suf = "bf16" if h.dtype == torch.bfloat16 else "f32"
        cell = getattr(native.library(), f"rb_lstm_bwd_{suf}")
        dh = dh.to(h.dtype).contiguous()
        dz = torch.empty(T, B, 4 * H, dtype=h.dtype)            # pre-activation gradients
        dc = torch.zeros(B, H)                                   # the cell's gradient from the step after
        rec = torch.zeros(B, H, dtype=h.dtype)                   # h's gradient from the step after: dz[t + 1] w_hh
        db = torch.zeros(4 * H)                                  # the bias gradient, summed by the cell
        for t in reversed(range(T)):
            if t < T - 1:
                torch.mm(dz[t + 1], w_hh, out=rec)
            cell(a[t].data_ptr(), c[t].data_ptr(), tc[t].data_ptr(), dh[t].data_ptr(), rec.data_ptr(),
                 dc.data_ptr(), dz[t].data_ptr(), db.data_ptr(), B, H)
        flat = dz.view(T * B, 4 * H)
        dx = torch.mm(flat, w_ih).view(T, B, -1) if ctx.needs_input_grad[0] else None
        dw_ih = flat.t().mm(x.reshape(T * B, -1))
        dw_hh = (dz[1:].reshape(-1, 4 * H).t().mm(h[:-1].reshape(-1, H)) if T > 1 else torch.zeros_like(w_hh))
        db = db.to(h.dtype)
        return dx, dw_ih, dw_hh, db, db, None
