"""Temporal Conv1D (paper §2.4): two 1-d convolutions (64 and 128 channels, kernel 3, "same"
padding) each with BatchNorm and ReLU, global average pooling over time, a linear classifier."""
from __future__ import annotations

import torch
from torch import nn

from rugbot.train import TorchClassifier
from rugbot.params import Conv1DParams

_P = Conv1DParams()   # the defaults live in rugbot/params/


class Conv1DNet(nn.Module):
    def __init__(self, n_features: int, n_classes: int = 7, channels: tuple[int, int] = _P.channels, kernel: int = _P.kernel):
        super().__init__()
        c1, c2 = channels
        self.body = nn.Sequential(
            nn.Conv1d(n_features, c1, kernel, padding=kernel // 2), nn.BatchNorm1d(c1), nn.ReLU(),
            nn.Conv1d(c1, c2, kernel, padding=kernel // 2), nn.BatchNorm1d(c2), nn.ReLU(),
        )
        self.head = nn.Linear(c2, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, W, F)
        h = self.body(x.transpose(1, 2))                   # (B, c2, W)
        return self.head(h.mean(dim=2))                    # global average pool -> (B, C)


class Conv1DClassifier(TorchClassifier):
    def __init__(self, channels: tuple[int, int] = _P.channels, kernel: int = _P.kernel, **kw):
        super().__init__(**kw)
        self.channels, self.kernel = tuple(channels), kernel

    def build(self, n_features: int) -> nn.Module:
        return Conv1DNet(n_features, 7, self.channels, self.kernel)
