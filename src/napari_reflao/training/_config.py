"""How to train: :class:`TrainConfig` (optimiser, schedule, stopping, precision, weight average).

The data come from a :class:`~napari_reflao.training.DataSource`; the config holds everything
else a run needs, as plain values, so that a checkpoint records it as JSON.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

from napari_reflao._util import check_int, refuse_unknown_keys
from napari_reflao.network import PRESETS

if TYPE_CHECKING:
    from collections.abc import Mapping

DEFAULT_STREAM_STEPS = 1000
"""Steps per epoch of an endless (on-the-fly) source when the config does not say."""
PRECISIONS = ("float32", "bfloat16")
"""Arithmetic of the training passes (:attr:`TrainConfig.precision`)."""


@dataclass(frozen=True)
class TrainConfig:
    """How to train (the data come from a :class:`DataSource`).

    Attributes
    ----------
    preset
        ``"network1"``, ``"network2"`` or ``"network3"``: kind of data and outputs.
    architecture
        ``"paper"`` or ``"resnet"`` (see :mod:`napari_reflao.network`).
    arch_options
        Architecture options (e.g. ``{"padding": "same"}``).
    epochs
        Maximum number of epochs.
    batch_size
        Samples per optimisation step **per process**.
    lr
        Adam learning rate (the paper: 1e-4).
    lr_decay
        Exponential decay per epoch: epoch ``e`` (from 0) trains at
        ``lr * lr_decay**max(e - lr_decay_start, 0)``, never below ``min_lr``. 1 (the default,
        the paper's constant rate) disables it. Unlike ``lr``, the schedule may change when a
        run is resumed (the next epochs follow the new schedule).
    lr_decay_start
        First epoch whose successor is decayed (the epochs up to it train at ``lr``).
    min_lr
        Floor of the decayed learning rate.
    betas, eps, weight_decay
        Adam parameters.
    loss
        ``"mae"`` (the paper) or ``"mse"``; validation is always MAE (radians).
    patience
        Early stopping: stop after this many epochs without a validation improvement larger than
        ``min_delta_rad``; ``None`` disables it.
    min_delta_rad
        Smallest validation-MAE decrease (radians) that counts as an improvement.
    seed
        Seed of the initial weights, the data order and dropout.
    steps_per_epoch
        Steps per epoch; ``None``: one pass over a finite source, :data:`DEFAULT_STREAM_STEPS`
        for an endless one. A finite source caps it at one pass.
    checkpoint_every_steps
        Also checkpoint every K optimisation steps (``None``: at the end of each epoch only).
    val_batch_size
        Batch size of validation (default: ``batch_size``).
    prefetch
        Training batches read (or rendered) ahead in a background thread, so that reading a
        store overlaps the optimisation step; 0 reads in the training loop.
    device
        ``"cpu"``, ``"cuda"``, ``"cuda:1"``...; default CUDA (the local rank's GPU) when
        available, else CPU.
    init_from
        Start from the weights of this model (a model directory or file, or a shipped model
        name such as ``"network2"``) instead of random weights: fine-tuning, e.g. the shipped
        model on data from your own rig. The model must have the preset's kind and outputs,
        the architecture, the number of modes and the input shape of this run; anything else
        is refused. Its optical parameters may differ (that is the point of fine-tuning).
        Ignored on resume (the checkpoint holds the weights).
    precision
        ``"float32"`` (default) or ``"bfloat16"``: the arithmetic of the training forward and
        backward passes. ``"bfloat16"`` runs convolutions and dense layers under
        :func:`torch.autocast` in bfloat16 while the weights, the optimiser state, the loss and
        validation stay float32 (mixed precision; no loss scaling is needed with bfloat16). It
        is 2-3x faster on CPUs with AVX-512 BF16 / AMX (Intel Xeon 4th generation and later)
        and on GPUs from NVIDIA Ampere on; elsewhere it is emulated and slower (a warning says
        so). The saved models are float32 either way. May change on resume.
    ema_decay
        Keep an exponential moving average of the weights (Polyak averaging): after every step
        ``ema = ema_decay * ema + (1 - ema_decay) * weights``, for the parameters and the
        batch-norm statistics alike, starting from the initial (or fine-tuning start) weights.
        Validation, the saved best model and :attr:`TrainingDone.model` then use the average,
        which is less noisy than the last step's weights (0.999 averages over about the last
        1000 steps). ``None`` (default) disables it. May change on resume (a checkpoint without
        an average starts one from its weights).
    """

    preset: str = field(default="network1", metadata={
        "help": "network1: independent, network2: coupled (mirror), network3: detection only "
                "(guide stars)"})
    architecture: str = field(default="paper", metadata={"help": "the paper's CNN or a ResNet"})
    arch_options: dict[str, Any] = field(default_factory=dict)
    epochs: int = field(default=10, metadata={"min": 1, "help": "maximum number of epochs"})
    batch_size: int = field(default=64, metadata={
        "min": 1, "help": "samples per optimisation step (per process)"})
    lr: float = field(default=1e-4, metadata={
        "gt": 0.0, "help": "Adam learning rate (the paper: 1e-4)"})
    lr_decay: float = 1.0
    lr_decay_start: int = 0
    min_lr: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    loss: str = "mae"
    patience: int | None = field(default=5, metadata={
        "min": 1, "help": "early stopping after this many epochs without improvement (None: off)"})
    min_delta_rad: float = 0.0
    seed: int = field(default=0, metadata={"min": 0, "help": "seed of the weights and data order"})
    steps_per_epoch: int | None = None
    checkpoint_every_steps: int | None = None
    val_batch_size: int | None = None
    prefetch: int = 2
    device: str | None = None
    init_from: str | None = None
    precision: str = field(default="float32", metadata={
        "choices": PRECISIONS,
        "help": "bfloat16: mixed precision, 2-3x faster on CPUs with AVX-512 BF16 / AMX and on "
                "Ampere+ GPUs (slower elsewhere); the saved model is float32 either way"})
    ema_decay: float | None = field(default=None, metadata={
        "gt": 0.0, "lt": 1.0, "help": "moving average of the weights, decay per step (e.g. "
        "0.999); validation and the saved model use it (None: off)"})

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; allowed: {', '.join(PRESETS)}")
        for name in ("epochs", "batch_size"):
            check_int(getattr(self, name), name, 1)
        check_int(self.seed, "seed", 0)
        check_int(self.lr_decay_start, "lr_decay_start", 0)
        for name in ("patience", "steps_per_epoch", "checkpoint_every_steps", "val_batch_size"):
            if getattr(self, name) is not None:
                check_int(getattr(self, name), name, 1)
        check_int(self.prefetch, "prefetch", 0)
        for name in ("lr", "eps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        d = self.lr_decay
        if not (isinstance(d, (int, float)) and 0.0 < d <= 1.0):
            raise ValueError(f"lr_decay must be a number in (0, 1], got {d!r}")
        for name in ("weight_decay", "min_delta_rad", "min_lr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        betas = tuple(float(b) for b in self.betas)
        if len(betas) != 2 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
        object.__setattr__(self, "betas", betas)
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"precision must be one of {', '.join(map(repr, PRECISIONS))}, "
                f"got {self.precision!r}"
            )
        e = self.ema_decay
        if e is not None and not (isinstance(e, (int, float)) and 0.0 < e < 1.0):
            raise ValueError(f"ema_decay must be a number in (0, 1) or None, got {e!r}")
        if self.loss not in ("mae", "mse"):
            raise ValueError(f"loss must be 'mae' or 'mse', got {self.loss!r}")
        if not isinstance(self.arch_options, dict):
            raise ValueError("arch_options must be a dict")
        if self.init_from is not None:
            if not isinstance(self.init_from, (str, os.PathLike)) or not str(self.init_from):
                raise ValueError(f"init_from must be a model path or name, got {self.init_from!r}")
            object.__setattr__(self, "init_from", str(self.init_from))

    def lr_at(self, epoch: int) -> float:
        """Learning rate of epoch ``epoch`` (from 0) under the decay schedule."""
        if self.lr_decay == 1:
            return self.lr
        return max(self.lr * self.lr_decay ** max(epoch - self.lr_decay_start, 0), self.min_lr)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (unknown keys are refused)."""
        refuse_unknown_keys(d, {f.name for f in fields(cls)}, "TrainConfig")
        d = dict(d)
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)

