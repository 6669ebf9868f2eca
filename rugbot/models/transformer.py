"""Transformer encoder over an 11 x 13 window (paper §2.4), nanoGPT style.

Linear embedding to d_model = 128 (+ sinusoidal positions, Vaswani et al. 2017), two post-norm
encoder layers (4 heads, feed-forward 256, ReLU, dropout -- the same math as
``nn.TransformerEncoderLayer`` with its defaults, checked in the tests), classification from the
centre token (position k), which attends to past and future frames.

Named speed options, not the paper's, each the same function of the same weights:
``center_token_only`` computes the last layer for the centre token only (keys and values still
come from every frame; ~1/3 fewer FLOPs); ``attention`` ``matmul`` or ``fused`` replace SDPA by the
cores of :mod:`rugbot.engine.attention`; packed or fused dropout masks (:mod:`rugbot.engine.dropout`)
replace ``nn.Dropout`` when the engine trains.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rugbot.engine import attention as cores
from rugbot.engine.dropout import dropout_add, relu_dropout
from rugbot.params import ATTENTIONS, TrainParams, TransformerParams, WindowParams
from rugbot.train import TorchClassifier

_P, _T, _W = TransformerParams(), TrainParams(), WindowParams().width   # the defaults live in rugbot/params/


class EncoderLayer(nn.Module):
    """Post-norm encoder layer: x = LN1(x + SA(x)); x = LN2(x + FF(x))."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float, attention: str = "sdpa"):
        super().__init__()
        if attention not in ATTENTIONS:
            raise ValueError(f"attention: {attention!r} is not one of {', '.join(ATTENTIONS)}")
        self.heads, self.p, self.attention = heads, dropout, attention
        self.attn_drop = nn.Dropout(dropout)  # dropout on the attention probabilities (matmul, fused)
        self.qkv = nn.Linear(d, 3 * d)       # packed in-projection, like nn.MultiheadAttention
        self.proj = nn.Linear(d, d)
        self.ff1, self.ff2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, center: int | None = None) -> torch.Tensor:
        a = self.self_attention(x, center)                        # (B, T|1, d)
        if center is not None:
            x = x[:, center:center + 1]                           # the centre query only: (B, 1, d)
        x = self.ln1(dropout_add(x, self.proj(a), self.drop))    # LN1(x + drop(proj(a)))
        x = self.ln2(dropout_add(x, self.ff2(relu_dropout(self.ff1(x), self.drop)), self.drop))
        return x

    def self_attention(self, x: torch.Tensor, center: int | None) -> torch.Tensor:
        """softmax(q k^T / sqrt(d_h)) v over the heads, merged: (B, T, d) -> (B, T|1, d)."""
        if self.attention != "sdpa":
            return cores.CORES[self.attention](self, x, center)
        B, T, d = x.shape
        if center is None:
            q, k, v = self.qkv(x).split(d, dim=2)                 # 3 x (B, T, d)
        else:
            q = F.linear(x[:, center:center + 1], self.qkv.weight[:d], self.qkv.bias[:d])  # (B, 1, d)
            k, v = F.linear(x, self.qkv.weight[d:], self.qkv.bias[d:]).split(d, dim=2)     # 2 x (B, T, d)
        q, k, v = (t.reshape(B, -1, self.heads, d // self.heads).transpose(1, 2) for t in (q, k, v))  # (B, h, T|1, d/h)
        a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.p if self.training else 0.0)
        return a.transpose(1, 2).reshape(B, -1, d)                # (B, T|1, d)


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
        return TransformerNet(n_features, self.width, 7, self.d_model, self.layers, self.heads, self.ff,
                              self.dropout, self.positional, self.center_token_only, self.train.attention)
