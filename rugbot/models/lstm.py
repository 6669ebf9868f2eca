"""Two-layer LSTM over the window (paper §2.4): input LayerNorm, 192 hidden units, hidden states
mean-pooled over the W frames, then a linear classifier.

``kernel="fused"`` (``train.lstm_kernel``, a named speed option, not the paper's) computes the same
LSTM with the same parameters in C (:mod:`rugbot.engine.lstm`).
"""
from __future__ import annotations

import torch
from torch import nn

from rugbot.engine.lstm import fused_lstm
from rugbot.params import LSTM_KERNELS, LSTMParams
from rugbot.train import TorchClassifier

_P = LSTMParams()   # the defaults live in rugbot/params.py


class LSTMNet(nn.Module):
    def __init__(self, n_features: int, n_classes: int = 7, hidden: int = _P.hidden, layers: int = _P.layers,
                 kernel: str = "torch"):
        super().__init__()
        if kernel not in LSTM_KERNELS:
            raise ValueError(f"lstm kernel: {kernel!r} is not one of {', '.join(LSTM_KERNELS)}")
        self.kernel = kernel
        self.norm = nn.LayerNorm(n_features)
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, W, F)
        x = self.norm(x)
        # under autocast (precision bf16) the layer computes in the autocast dtype, as nn.LSTM would
        dt = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
        if self.kernel == "fused" and x.device.type == "cpu" and dt in (torch.float32, torch.bfloat16):
            h = fused_lstm(self.lstm, x.transpose(0, 1), dt)   # (W, B, hidden): time-major
            return self.head(h.mean(dim=0))                # mean over frames -> (B, C)
        if torch.is_autocast_enabled("cpu") and x.device.type == "cpu":
            # bf16 autocast: the weights and input cast once, as autocast would; its own path fails in
            # oneDNN on CPUs without AVX-512 ("could not create a primitive descriptor")
            with torch.autocast("cpu", enabled=False):
                low = {n: w.to(dt) for n, w in self.lstm.named_parameters()}
                h, _ = torch.func.functional_call(self.lstm, low, (x.to(dt),))
            return self.head(h.mean(dim=1))
        h, _ = self.lstm(x)                                # (B, W, hidden), last layer's states
        return self.head(h.mean(dim=1))                    # mean over frames -> (B, C)


class LSTMClassifier(TorchClassifier):
    def __init__(self, hidden: int = _P.hidden, layers: int = _P.layers, **kw):
        super().__init__(**kw)
        self.hidden, self.layers = hidden, layers

    def build(self, n_features: int) -> nn.Module:
        return LSTMNet(n_features, 7, self.hidden, self.layers, self.train.lstm_kernel)
