"""The progress events that :func:`~napari_reflao.training.train` yields.

One :class:`StepProgress` per optimisation step, one :class:`EpochProgress` per epoch (after
its validation) and one :class:`TrainingDone` at the end; losses and MAEs in radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

@dataclass(frozen=True)
class TrainingEvent:
    """Base of the progress events yielded by :func:`train`."""

    epoch: int
    """Epoch index, 0-based (the epoch the event belongs to)."""
    global_step: int
    """Optimisation steps done so far in the whole run."""


@dataclass(frozen=True)
class StepProgress(TrainingEvent):
    """After one optimisation step."""

    step: int
    """Steps done in this epoch (1 .. steps_per_epoch)."""
    steps_per_epoch: int
    train_loss: float
    """Loss of this step (radians for MAE, radians^2 for MSE)."""
    samples_per_s: float
    """Training throughput of the epoch so far, all processes together."""
    checkpointed: bool = False


@dataclass(frozen=True)
class EpochProgress(TrainingEvent):
    """After an epoch and its validation."""

    epochs: int
    """Maximum number of epochs of the run."""
    train_loss: float
    """Mean training loss of the epoch."""
    val_mae_rad: float
    """Validation MAE (radians, modes Z2..ZJ of all output paths)."""
    val_mae_by_path: dict[str, float]
    """Validation MAE per output path (``"exc"``, ``"det"``)."""
    best_val_mae_rad: float
    improved: bool
    samples_per_s: float
    stopped_early: bool = False


@dataclass(frozen=True)
class TrainingDone(TrainingEvent):
    """The run finished (all epochs, early stop, or nothing left to resume)."""

    epochs_completed: int
    best_val_mae_rad: float
    stopped_early: bool
    model_path: str
    """Directory of the best model (by validation MAE), written by rank 0."""
    checkpoint_path: str
    history: list[dict[str, Any]]
    """One dict per epoch: train_loss, val_mae_rad and per path (radians)."""
    model: nn.Module | None = field(default=None, repr=False, compare=False)
    """This process's network with its final weights (the best ones are at ``model_path``); the
    weight average when :attr:`TrainConfig.ema_decay` is set."""
