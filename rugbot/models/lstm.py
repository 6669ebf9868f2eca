"""Two-layer LSTM over the window (paper §2.4): input LayerNorm, 192 hidden units,
hidden states mean-pooled over the W frames, then a linear classifier."""
from __future__ import annotations

import torch
from torch import nn

from rugbot.train import TorchClassifier
from rugbot.params import LSTMParams

_P = LSTMParams()   # the defaults live in rugbot/params.py


class LSTMNet(nn.Module):
    def __init__(self, n_features: int, n_classes: int = 7, hidden: int = _P.hidden, layers: int = _P.layers):
        super().__init__()
        self.norm = nn.LayerNorm(n_features)
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, W, F)
        h, _ = self.lstm(self.norm(x))                     # (B, W, hidden), last layer's states
        return self.head(h.mean(dim=1))                    # mean over frames -> (B, C)


class LSTMClassifier(TorchClassifier):
    def __init__(self, hidden: int = _P.hidden, layers: int = _P.layers, **kw):
        super().__init__(**kw)
        self.hidden, self.layers = hidden, layers

    def build(self, n_features: int) -> nn.Module:
        return LSTMNet(n_features, 7, self.hidden, self.layers)
