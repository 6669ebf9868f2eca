"""Which weights a run keeps (``train.weights``, named stabilising options; ``last`` is the paper's).

Why: the real-domain F1 swings by about +-0.1 from epoch to epoch while the training loss falls
steadily (notebook 07), so the last epoch is a draw from that swing. :class:`Candidates` follows
the trajectory from the side, never changing it, and keeps what each option would keep:

* ``last``: the last epoch's weights (the paper's);
* ``best_val``: the epoch with the best validation macro-F1 (real val clips);
* ``swa``: the mean of the weights at the end of the last ``swa_epochs`` epochs (stochastic
  weight averaging over epoch ends, as ``torch.optim.swa_utils.AveragedModel`` with equal weights);
* ``ema``: an exponential moving average of the weights after every step, with a horizon of
  ``ema_epochs`` epochs.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from rugbot.params import WEIGHTS


class Candidates:
    """The weights each ``train.weights`` option would keep, followed beside the training
    trajectory, which it never changes (it only reads the weights).

    * ``last``: the module itself;
    * ``best_val``: a copy of the weights at the epoch end with the highest validation macro-F1
      (the first such epoch on ties);
    * ``swa``: the running mean of the weights at the end of each of the last ``swa_epochs`` epochs;
    * ``ema``: after every optimiser step ``e <- e + (1 - d) (w - e)`` with
      ``d = 1 - 1 / (ema_epochs * batches_per_epoch)``, started from the initial weights.

    Floating-point entries of the state dict (weights and BatchNorm running statistics) are
    averaged; integer ones (BatchNorm's batch counter) come from the last epoch.
    """

    def __init__(self, module: nn.Module, epochs: int, batches_per_epoch: int, swa_epochs: int, ema_epochs: float):
        self.module = module
        self.state = module.state_dict()                  # detached views of the live tensors
        self.floats = [k for k, v in self.state.items() if v.is_floating_point()]
        self._live = [self.state[k] for k in self.floats]
        self.ema = [v.detach().clone() for v in self._live]
        self.decay = 1.0 - 1.0 / max(ema_epochs * batches_per_epoch, 1.0)
        self.swa_from = max(epochs - swa_epochs, 0)       # 0-based first epoch whose end is averaged
        self.swa_sum: list[torch.Tensor] | None = None
        self.swa_n = 0
        self.best: dict | None = None
        self.best_f1, self.best_epoch = -math.inf, -1

    @torch.no_grad()
    def step(self) -> None:
        """After an optimiser step: move the moving average."""
        torch._foreach_lerp_(self.ema, self._live, 1.0 - self.decay)

    @torch.no_grad()
    def epoch_end(self, epoch: int, val_f1: float | None) -> None:
        if epoch >= self.swa_from:
            if self.swa_sum is None:
                self.swa_sum = [v.detach().clone().double() for v in self._live]
            else:
                torch._foreach_add_(self.swa_sum, [v.double() for v in self._live])
            self.swa_n += 1
        if val_f1 is not None and val_f1 > self.best_f1:
            self.best_f1, self.best_epoch = val_f1, epoch
            self.best = {k: v.detach().clone() for k, v in self.state.items()}

    def weights(self, name: str) -> dict:
        """The state dict option ``name`` keeps (copies; the module is not changed)."""
        cur = {k: v.detach().clone() for k, v in self.state.items()}
        if name == "last":
            return cur
        if name == "best_val":
            if self.best is None:
                raise ValueError("train.weights=best_val needs validation data (none was given to fit)")
            return {k: v.clone() for k, v in self.best.items()}
        if name == "swa":
            avg = [(t / self.swa_n).to(v.dtype) for t, v in zip(self.swa_sum, self._live)]
        elif name == "ema":
            avg = [t.clone() for t in self.ema]
        else:
            raise ValueError(f"train.weights: {name!r} is not one of {', '.join(WEIGHTS)}")
        return cur | dict(zip(self.floats, avg))
