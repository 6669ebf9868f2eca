"""The training forward pass at a resolved ``train.precision`` (named speed options; fp32 is the paper's).

* ``fp32``: the module as it is.
* ``bf16``: ``torch.autocast(device, torch.bfloat16)`` around the forward pass (weights, optimiser
  and loss stay fp32); fast where the CPU has avx512_bf16 / AMX.
* ``bf16_master``: the forward pass runs on bf16 copies of the fp32 master weights, cast once a
  step (``torch.func.functional_call``) instead of once per op as autocast does; gradients flow
  back through the casts to the fp32 weights, which Adam updates.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn
from torch.func import functional_call


def autocast(precision: str, device: str = "cpu"):
    """bf16 autocast for ``precision == "bf16"``, else nothing."""
    if precision == "bf16":
        return torch.autocast(device, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def forward_fn(module: nn.Module, precision: str, device: str):
    """The training forward pass ``xb -> logits`` for ``precision``."""
    if precision == "bf16_master":
        # BatchNorm keeps fp32 weights: its running statistics are fp32 buffers updated in place,
        # and the CPU kernel takes bf16 input with fp32 parameters
        keep = {f"{n}.{pn}" if n else pn for n, m in module.named_modules()
                if isinstance(m, nn.modules.batchnorm._BatchNorm) for pn, _ in m.named_parameters(recurse=False)}
        params = {n: p for n, p in module.named_parameters() if n not in keep}

        def forward(xb):
            # one cast per weight per step; autograd carries the gradient back to the fp32 master
            low = {n: p.to(torch.bfloat16) for n, p in params.items()}
            return functional_call(module, low, (xb.to(torch.bfloat16),), strict=False)
        return forward

    def forward(xb):
        with autocast(precision, device):
            return module(xb)
    return forward
