"""Two-layer LSTM over the window (paper §2.4): input LayerNorm, 192 hidden units,
hidden states mean-pooled over the W frames, then a linear classifier.

``kernel="fused"`` (``train.lstm_kernel``, a named speed option, not the paper's) computes the
same LSTM with the same parameters (``nn.LSTM``'s, so state dicts are interchangeable) in another
order: each layer's input products for all W frames as one matmul, one small matmul per frame for
the recurrence, the cells in C (rugbot/native/lstm.c, one call a frame), and in backward the
weight gradients as one matmul over all frames. Profile that motivated it (the paper profile's
LSTM step in fp32, one thread, batch 512, Intel Xeon without AMX): 535 ms a step, 94 % of it in
PyTorch's oneDNN kernels (``mkldnn_rnn_layer`` forward 192 ms, its backward 310 ms), about
28 GFLOP/s (15 GFLOP a step, counted from the shapes) where this host's matmuls of the same
shapes run at 47-63 GFLOP/s. The cell also adds the bias, which ``addmm`` had copied into every
row (14 ms a layer), and sums the bias gradient. Fused, the step is 343-377 ms (torch's 464-498
in the same script); matmuls were 254 ms of its 365 ms profile (before the bias moved into the cell);
``benchmarks/lstm_throughput.py``: 1.26-1.55x torch's with one run per core, 1.36-1.38x per
CPU-second, F1 the same to three decimals (same host; not measured with AMX).
"""
from __future__ import annotations

import torch
from torch import nn

from rugbot import native
from rugbot.params import LSTMParams
from rugbot.train import TorchClassifier, engine_options

_P = LSTMParams()   # the defaults live in rugbot/params.py
KERNELS = ("torch", "fused")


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


class LSTMNet(nn.Module):
    def __init__(self, n_features: int, n_classes: int = 7, hidden: int = _P.hidden, layers: int = _P.layers,
                 kernel: str = "torch"):
        super().__init__()
        if kernel not in KERNELS:
            raise ValueError(f"lstm kernel: {kernel!r} is not one of {', '.join(KERNELS)}")
        self.kernel = kernel
        self.norm = nn.LayerNorm(n_features)
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, W, F)
        x = self.norm(x)
        # under autocast (precision bf16) the layer computes in the autocast dtype, as nn.LSTM would
        dt = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
        if self.kernel == "fused" and x.device.type == "cpu" and dt in (torch.float32, torch.bfloat16):
            h = x.transpose(0, 1).to(dt).contiguous()      # (W, B, F): time-major, each frame contiguous
            keep = torch.is_grad_enabled()                 # else (evaluation) no state is kept per frame
            with torch.autocast("cpu", enabled=False):
                for k in range(self.lstm.num_layers):
                    h = _FusedLSTMLayer.apply(h, *(getattr(self.lstm, f"{n}_l{k}").to(dt)
                                                    for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")), keep)
            return self.head(h.mean(dim=0))                # mean over frames -> (B, C)
        h, _ = self.lstm(x)                                # (B, W, hidden), last layer's states
        return self.head(h.mean(dim=1))                    # mean over frames -> (B, C)


class LSTMClassifier(TorchClassifier):
    def __init__(self, hidden: int = _P.hidden, layers: int = _P.layers, **kw):
        super().__init__(**kw)
        self.hidden, self.layers = hidden, layers

    def build(self, n_features: int) -> nn.Module:
        kernel = engine_options(self.train.precision, self.train.dropout_masks, self.train.attention,
                                self.train.device, self.train.lstm_kernel)["lstm_kernel"]
        return LSTMNet(n_features, 7, self.hidden, self.layers, kernel)
