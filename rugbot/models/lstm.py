"""Two-layer LSTM over the window (paper §2.4): input LayerNorm, 192 hidden units, hidden states
mean-pooled over the W frames, then a linear classifier.

``pool="last"`` (the last frame's hidden state instead of the mean) and ``input_norm=False`` (no
input LayerNorm) are readings of §2.4 that the paper's text leaves open, not the paper's; the
diagnostics of notebook 10 train them (:data:`rugbot.diagnostics.LSTM_CANDIDATES`).

``kernel="fused"`` (``train.lstm_kernel``, a named speed option, not the paper's) computes the same
LSTM with the same parameters in C (:mod:`rugbot.engine.lstm`).
"""
from __future__ import annotations

import torch
from torch import nn

from rugbot.engine.lstm import fused_lstm
from rugbot.params import LSTM_KERNELS, LSTMParams
from rugbot.train import TorchClassifier

_P = LSTMParams()   # the defaults live in rugbot/params/
POOLS = ("mean", "last")


class LSTMNet(nn.Module):
    def __init__(self, n_features: int, n_classes: int = 7, hidden: int = _P.hidden, layers: int = _P.layers,
                 kernel: str = "torch", pool: str = "mean", input_norm: bool = True):
        super().__init__()
        if kernel not in LSTM_KERNELS:
            raise ValueError(f"lstm kernel: {kernel!r} is not one of {', '.join(LSTM_KERNELS)}")
        if pool not in POOLS:
            raise ValueError(f"lstm pool: {pool!r} is not one of {', '.join(POOLS)}")
        self.kernel, self.pool = kernel, pool
        self.norm = nn.LayerNorm(n_features) if input_norm else nn.Identity()
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, W, F)
        x = self.norm(x)
        # under autocast (precision bf16) the layer computes in the autocast dtype, as nn.LSTM would
        dt = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
        if self.kernel == "fused" and x.device.type == "cpu" and dt in (torch.float32, torch.bfloat16):
            h = fused_lstm(self.lstm, x.transpose(0, 1), dt)   # (W, B, hidden): time-major
            return self.head(h.mean(dim=0) if self.pool == "mean" else h[-1])   # over frames -> (B, C)
        if torch.is_autocast_enabled("cpu") and x.device.type == "cpu":
            # bf16 autocast: the weights and input cast once, as autocast would; its own path fails in
            # oneDNN on CPUs without AVX-512 ("could not create a primitive descriptor")
            with torch.autocast("cpu", enabled=False):
                low = {n: w.to(dt) for n, w in self.lstm.named_parameters()}
                h, _ = torch.func.functional_call(self.lstm, low, (x.to(dt),))
            return self.head(self._pool(h))
        h, _ = self.lstm(x)                                # (B, W, hidden), last layer's states
        return self.head(self._pool(h))                    # (B, C)

    def _pool(self, h: torch.Tensor) -> torch.Tensor:      # (B, W, hidden) -> (B, hidden)
        return h.mean(dim=1) if self.pool == "mean" else h[:, -1]


class LSTMClassifier(TorchClassifier):
    def __init__(self, hidden: int = _P.hidden, layers: int = _P.layers, pool: str = "mean", input_norm: bool = True, **kw):
        super().__init__(**kw)
        self.hidden, self.layers, self.pool, self.input_norm = hidden, layers, pool, input_norm

    def build(self, n_features: int) -> nn.Module:
        return LSTMNet(n_features, 7, self.hidden, self.layers, self.train.lstm_kernel, self.pool, self.input_norm)
