"""A running average of the weights (Polyak averaging, :attr:`TrainConfig.ema_decay`).

The average is less noisy than the last step's weights: validation, the saved best model and
the returned network use it when it is kept.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import nn


class _WeightAverage:
    """An exponential moving average of ``model``'s parameters and buffers.

    It starts from ``state`` (a checkpoint's average) or else from ``model``'s current weights;
    :meth:`update` after every step folds the live weights in.
    """

    def __init__(
        self, model: nn.Module, decay: float, state: dict[str, torch.Tensor] | None = None
    ) -> None:
        self.decay = decay
        self.module = copy.deepcopy(model).eval().requires_grad_(False)
        if state is not None:
            self.module.load_state_dict(state)
        live = model.state_dict(keep_vars=True)
        # the underlying tensors, so that an update is in place and outside autograd
        self._pairs = [
            (v.data, live[k].data) for k, v in self.module.state_dict(keep_vars=True).items()
        ]

    @torch.no_grad()
    def update(self) -> None:
        """``avg = decay * avg + (1 - decay) * live`` for float tensors; counters are copied."""
        for avg, live in self._pairs:
            if avg.is_floating_point():
                avg.lerp_(live, 1.0 - self.decay)
            else:
                avg.copy_(live)
