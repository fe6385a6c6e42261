"""Training the networks: data sources, the training loop (a generator of progress), checkpoints.

The loop, :func:`train`, is a generator: it yields a :class:`StepProgress` after every
optimisation step, an :class:`EpochProgress` after every epoch (with the validation MAE) and one
:class:`TrainingDone` at the end. A CLI draws a progress bar from them, a GUI a live plot (run
the generator in a worker thread); stopping the iteration stops training, and the last
checkpoint lets ``resume=True`` continue exactly where it stopped.

Data sources (:class:`DataSource`):

- :class:`StoreSource` -- a zarr dataset store (``napari_reflao.datasets`` store API), split
  into training and validation samples by a seeded permutation.
- :class:`SimulatorSource` -- **no store**: an endless stream drawn on the fly from the direct
  simulator (:class:`~napari_reflao.optics.ForwardModel`, torch backend, on the training
  device) with :func:`~napari_reflao.datasets.draw_modulations`. Sample ``i`` of the stream is a
  pure function of ``(seed, i)``; indices ``0 .. val_size - 1`` are the fixed validation set,
  rendered once, and training batches continue from ``val_size`` on.
- :class:`ArraySource` -- in-memory arrays (tests, benchmarks, small experiments).

Defaults follow the paper's Methods: mean absolute error (MAE) loss, Adam at learning rate
1e-4. The loss and every reported MAE are in radians, averaged over the modes ``Z2..ZJ`` of the
network's output paths (piston is not a degree of freedom and is left out of loss and metrics).

Output directory of a run::

    OUT/checkpoint.safetensors   latest state (model + optimizer tensors; JSON counters in the
                                 safetensors header); replaced atomically every epoch (and every
                                 ``checkpoint_every_steps`` steps)
    OUT/model/                   best model so far by validation MAE (network.save_model format)
    OUT/history.json             per-epoch losses (plain JSON, for plots)

Reproducibility: the model is initialised from ``seed``; the data order of epoch ``e`` is a
function of ``(seed, e)``; dropout draws at global step ``g`` on rank ``r`` come from
``torch.manual_seed(f(seed, r, g))``. The RNG state is therefore a function of the counters
stored in the checkpoint, and a resumed run is bit-identical to an uninterrupted one on the
same machine and world size (it refuses another world size).

Distributed training: launch the same command under ``torchrun --nproc-per-node K``; each
process reads ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``, joins the process group (NCCL on
CUDA, gloo on CPU), trains a :class:`~torch.nn.parallel.DistributedDataParallel` replica on its
own shard of every epoch (or of the stream), and rank 0 writes the files.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch
from torch import nn

from napari_reflao import __version__
from napari_reflao.datasets import DATASET_KINDS, draw_modulations
from napari_reflao._util import to_plain
from napari_reflao.network import (
    PRESETS,
    ModelSpec,
    build_from_spec,
    normalise_input,
    save_model,
    spec_for_preset,
)

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping

    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample

__all__ = [
    "CHECKPOINT_FILE",
    "DEFAULT_STREAM_STEPS",
    "PRECISIONS",
    "ArraySource",
    "CheckpointError",
    "DataSource",
    "EpochProgress",
    "SimulatorSource",
    "StepProgress",
    "StoreSource",
    "TrainConfig",
    "TrainingDone",
    "TrainingEvent",
    "load_checkpoint",
    "output_targets",
    "train",
]

CHECKPOINT_FILE = "checkpoint.safetensors"
MODEL_DIR = "model"
HISTORY_FILE = "history.json"
DEFAULT_STREAM_STEPS = 1000
"""Steps per epoch of an endless (on-the-fly) source when the config does not say."""
PRECISIONS = ("float32", "bfloat16")
"""Arithmetic of the training passes (:attr:`TrainConfig.precision`)."""

_CKPT_FORMAT = "napari-reflao-checkpoint"
_CKPT_VERSION = 1
_CKPT_KEY = "napari_reflao.checkpoint"

Batch = tuple[Any, Any]  # (uint8 (B, P, M, M), float32 (B, 2, J)); numpy or torch


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupted, or belongs to a different run."""


# ----------------------------------------------------------------------------- configuration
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

    preset: str = "network1"
    architecture: str = "paper"
    arch_options: dict[str, Any] = field(default_factory=dict)
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-4
    lr_decay: float = 1.0
    lr_decay_start: int = 0
    min_lr: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    loss: str = "mae"
    patience: int | None = 5
    min_delta_rad: float = 0.0
    seed: int = 0
    steps_per_epoch: int | None = None
    checkpoint_every_steps: int | None = None
    val_batch_size: int | None = None
    prefetch: int = 2
    device: str | None = None
    init_from: str | None = None
    precision: str = "float32"
    ema_decay: float | None = None

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; allowed: {', '.join(PRESETS)}")
        for name in ("epochs", "batch_size"):
            _check_int(getattr(self, name), name, 1)
        _check_int(self.seed, "seed", 0)
        _check_int(self.lr_decay_start, "lr_decay_start", 0)
        for name in ("patience", "steps_per_epoch", "checkpoint_every_steps", "val_batch_size"):
            if getattr(self, name) is not None:
                _check_int(getattr(self, name), name, 1)
        _check_int(self.prefetch, "prefetch", 0)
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
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {', '.join(unknown)}")
        d = dict(d)
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


def _check_int(v: object, name: str, minimum: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


# ----------------------------------------------------------------------------- events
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


# ----------------------------------------------------------------------------- data sources
class DataSource(Protocol):
    """Where training and validation samples come from.

    Batches are ``(images, coefficients)``: uint8 ``(B, P, M, M)`` and float32 ``(B, 2, J)``
    (rows exc, det; radians), as numpy arrays or torch tensors.
    """

    kind: str
    n_modes: int
    input_shape: tuple[int, int, int]

    def describe(self) -> dict[str, Any]:
        """Plain JSON provenance; a resumed run must describe its data identically."""
        ...

    def optical_params(self) -> dict[str, Any]:
        """Optics of the data (plain dict), stored in the model metadata."""
        ...

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Prepare for training on ``device`` as process ``rank`` of ``world_size``."""
        ...

    def train_steps(self, batch_size: int) -> int | None:
        """Steps in one pass over the training samples per process; ``None``: endless."""
        ...

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """``n_steps`` batches of this process, from step ``first_step`` of ``epoch``.

        ``global_step`` is the run's step count at ``first_step`` (endless sources index their
        stream by it).
        """
        ...

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The share of the fixed validation set of this process."""
        ...


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation indices (the store API's :func:`split_indices`), both non-empty."""
    from napari_reflao.datasets import split_indices

    if not (0.0 < float(val_fraction) < 1.0):
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    train_idx, val_idx = split_indices(int(n), float(val_fraction), int(seed))
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError(
            f"{n} samples with val_fraction={val_fraction} leave an empty training or "
            "validation set; use more samples or another val_fraction"
        )
    return train_idx, val_idx


def _sub_seed(*words: int) -> int:
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


class _IndexedSource:
    """Shared logic of finite sources.

    A seeded training/validation split, and per epoch an order of the training samples cut
    into one equal contiguous block per process.
    """

    kind: str
    n_modes: int
    input_shape: tuple[int, int, int]

    def __init__(self, n: int, val_fraction: float, seed: int) -> None:
        self.val_fraction = float(val_fraction)
        self.seed = _check_int(seed, "seed", 0)
        self.train_idx, self.val_idx = _split(n, self.val_fraction, self.seed)
        self.rank, self.world_size = 0, 1

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        raise NotImplementedError

    def _epoch_order(self, epoch: int) -> np.ndarray:
        """All training indices in the order of ``epoch`` (a seeded permutation)."""
        return np.random.default_rng([self.seed, 0xE90C, epoch]).permutation(self.train_idx)

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Remember this process's rank (finite sources read on the CPU)."""
        self.rank, self.world_size = rank, world_size

    def _per_rank(self) -> int:
        return len(self.train_idx) // self.world_size

    def train_steps(self, batch_size: int) -> int | None:
        """Full batches in one pass per process (the last partial batch is dropped)."""
        return self._per_rank() // batch_size

    def _epoch_block(self, epoch: int) -> np.ndarray:
        per = self._per_rank()
        return self._epoch_order(epoch)[self.rank * per : (self.rank + 1) * per]

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches ``first_step .. first_step + n_steps - 1`` of this rank's block of ``epoch``."""
        block = self._epoch_block(epoch)
        idx = block[first_step * batch_size : (first_step + n_steps) * batch_size]
        return self._read(idx, batch_size)

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The validation samples of this rank, in order."""
        per = math.ceil(len(self.val_idx) / self.world_size)
        return self._read(self.val_idx[self.rank * per : (self.rank + 1) * per], batch_size)


class ArraySource(_IndexedSource):
    """In-memory samples.

    Parameters
    ----------
    images
        uint8 ``(N, P, M, M)`` focus stacks.
    coefficients
        ``(N, 2, J)`` excitation/detection coefficients (radians).
    kind
        Dataset kind the samples follow.
    val_fraction, seed
        Validation split (``napari_reflao.datasets.split_indices``) and epoch order.
    optical_params
        Optics the images came from (plain dict), for the model metadata.
    name
        A label for provenance.
    """

    def __init__(
        self,
        images: np.ndarray,
        coefficients: np.ndarray,
        kind: str,
        *,
        val_fraction: float = 0.1,
        seed: int = 0,
        optical_params: dict[str, Any] | None = None,
        name: str = "arrays",
    ) -> None:
        images = np.asarray(images)
        coefficients = np.asarray(coefficients, dtype=np.float32)
        if images.dtype != np.uint8 or images.ndim != 4:
            raise ValueError(
                f"images must be uint8 (N, P, M, M), got {images.dtype} {images.shape}"
            )
        if coefficients.ndim != 3 or coefficients.shape[:2] != (images.shape[0], 2):
            raise ValueError(
                f"coefficients must be (N, 2, J) with N = {images.shape[0]}, "
                f"got {coefficients.shape}"
            )
        if kind not in DATASET_KINDS:
            raise ValueError(f"unknown dataset kind {kind!r}")
        self.images, self.coefficients = images, coefficients
        self.kind, self.n_modes = kind, int(coefficients.shape[2])
        self.input_shape = tuple(int(s) for s in images.shape[1:])  # type: ignore[assignment]
        self._optics = to_plain(dict(optical_params or {}))
        self.name = name
        super().__init__(images.shape[0], val_fraction, seed)

    def describe(self) -> dict[str, Any]:
        """Provenance: name, size, shape, kind, split, a digest of the arrays."""
        h = hashlib.sha256(np.ascontiguousarray(self.images).tobytes())
        h.update(np.ascontiguousarray(self.coefficients).tobytes())
        return {
            "source": "arrays", "name": self.name, "n_samples": int(self.images.shape[0]),
            "kind": self.kind, "n_modes": self.n_modes, "input_shape": list(self.input_shape),
            "val_fraction": self.val_fraction, "seed": self.seed, "sha256": h.hexdigest(),
        }

    def optical_params(self) -> dict[str, Any]:
        """The optics passed at construction."""
        return dict(self._optics)

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        for s in range(0, len(indices), batch_size):
            i = indices[s : s + batch_size]
            yield self.images[i], self.coefficients[i]


class StoreSource(_IndexedSource):
    """A zarr dataset store (``napari_reflao.datasets.open_store`` / ``iter_batches``).

    Parameters
    ----------
    path
        The store.
    val_fraction, seed
        Validation split (``napari_reflao.datasets.split_indices``) and epoch order.

    Notes
    -----
    The store is read a whole chunk at a time. Each epoch the chunks are put in a seeded random
    order, the training samples in that order are cut into one contiguous block per process
    (so each process reads about ``1 / world_size`` of the chunks), and each process draws its
    batches from its block with ``iter_batches(..., shuffle=True)`` (a shuffle buffer over a
    few chunks). Resuming in the middle of an epoch reads and skips the batches already done.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, val_fraction: float = 0.1, seed: int = 0
    ) -> None:
        self.path = Path(path)
        self.store = _store_api("open_store")(self.path)
        n = len(self.store)
        if n < 2:
            raise ValueError(f"dataset {self.path} holds {n} samples; training needs at least 2")
        attrs = self.store.attrs
        self.kind = str(attrs.get("kind"))
        if self.kind not in DATASET_KINDS:
            raise ValueError(f"dataset {self.path} has unknown kind {self.kind!r}")
        self.n_modes = int(attrs["n_modes"])
        self.input_shape = tuple(int(s) for s in attrs["image_shape"])  # type: ignore[assignment]
        self.chunk_size = int(attrs.get("chunk_size", 1))
        self._attrs = attrs
        super().__init__(n, val_fraction, seed)

    def describe(self) -> dict[str, Any]:
        """Provenance: path, size, kind, split and the store's identifying attrs."""
        keep = ("kind", "recipe", "scale", "coupling", "seed", "n_modes", "image_shape",
                "backend", "config_sha256", "created", "software_version")
        return {
            "source": "store", "path": str(self.path.resolve()), "n_samples": len(self.store),
            "kind": self.kind, "n_modes": self.n_modes, "input_shape": list(self.input_shape),
            "val_fraction": self.val_fraction, "seed": self.seed,
            "attrs": {k: to_plain(self._attrs[k]) for k in keep if k in self._attrs},
        }

    def optical_params(self) -> dict[str, Any]:
        """The store's optics, camera, sample and recipe (attrs), as plain data."""
        keep = ("optics", "camera", "sample", "scale", "coupling", "backend", "config")
        return {k: to_plain(self._attrs[k]) for k in keep if k in self._attrs}

    def _epoch_order(self, epoch: int) -> np.ndarray:
        chunk_of = self.train_idx // self.chunk_size
        chunks = np.unique(chunk_of)
        order = np.random.default_rng([self.seed, 0xE90C, epoch]).permutation(chunks)
        rank_of_chunk = np.empty(int(chunks.max()) + 1, dtype=np.int64)
        rank_of_chunk[order] = np.arange(order.size)
        return self.train_idx[np.argsort(rank_of_chunk[chunk_of], kind="stable")]

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches ``first_step .. first_step + n_steps - 1`` of this rank's block of ``epoch``."""
        iter_batches = _store_api("iter_batches")
        block = self._epoch_block(epoch)
        it = iter_batches(
            self.store, batch_size, indices=block, shuffle=True,
            seed=_sub_seed(self.seed, 0xB10C, epoch, self.rank), drop_last=True,
        )
        return itertools.islice(it, first_step, first_step + n_steps)

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        if len(indices) == 0:
            return iter(())
        iter_batches = _store_api("iter_batches")
        idx = np.asarray(indices)
        return iter(iter_batches(self.store, batch_size, indices=idx, shuffle=False))


def _store_api(name: str) -> Any:
    """A function of the dataset store API (``napari_reflao.datasets``)."""
    from napari_reflao import datasets

    fn = getattr(datasets, name, None)
    if fn is None:
        raise ValueError(
            f"this napari-reflao has no dataset store (napari_reflao.datasets.{name} is missing); "
            "train on the fly instead (SimulatorSource / --on-the-fly)"
        )
    return fn


def _unplain(obj: Any) -> Any:
    """Undo :func:`_plain`'s strings for non-finite floats."""
    if isinstance(obj, dict):
        return {k: _unplain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unplain(v) for v in obj]
    if obj in ("inf", "-inf", "nan"):
        return float(obj)
    return obj


class SimulatorSource:
    """Samples drawn on the fly from the direct simulator (no dataset store).

    Parameters
    ----------
    kind
        Dataset kind (``"independent"``, ``"coupled"``, ``"detection"``).
    n_modes
        ``J``, Zernike modes per path.
    scale
        Recipe scale factor (see :func:`~napari_reflao.datasets.recipe_coefficients`); the
        literal recipe (``1``) needs a fine pupil grid.
    params, imperfections, sample, camera
        The simulated microscope (defaults: the paper's optics, typical imperfections, a mirror
        at focus, a noisy auto-exposed camera).
    coupling
        Relative exc/det variation of ``"coupled"`` data (0.3: the paper's +/-30 %).
    seed
        Stream seed: sample ``i`` depends only on ``(seed, i)``.
    val_size
        Samples ``0 .. val_size - 1`` form the validation set (rendered once).
    render_batch
        Samples per call to the forward model (memory bound).

    Notes
    -----
    Process ``r`` of ``W`` at global step ``g`` with per-process batch ``B`` trains on samples
    ``val_size + (g W + r) B .. + B - 1``; the camera noise of that batch is seeded by
    ``(seed, first sample index)``.
    """

    def __init__(
        self,
        kind: str,
        n_modes: int = 28,
        *,
        scale: float = 0.25,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        sample: Sample | None = None,
        camera: CameraModel | None = None,
        coupling: float = 0.3,
        seed: int = 0,
        val_size: int = 1024,
        render_batch: int = 64,
    ) -> None:
        from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample

        if kind not in DATASET_KINDS:
            raise ValueError(f"unknown dataset kind {kind!r}; allowed: {', '.join(DATASET_KINDS)}")
        self.kind = kind
        self.n_modes = _check_int(n_modes, "n_modes", 2)
        self.scale = float(scale)
        self.coupling = float(coupling)
        self.seed = _check_int(seed, "seed", 0)
        self.val_size = _check_int(val_size, "val_size", 1)
        self.render_batch = _check_int(render_batch, "render_batch", 1)
        self.params = params if params is not None else OpticalParams()
        self.imperfections = imperfections if imperfections is not None else Imperfections.typical()
        self.sample = sample if sample is not None else Sample()
        self.camera = camera if camera is not None else CameraModel()
        self.input_shape = (
            self.params.n_planes, self.params.camera_size_px, self.params.camera_size_px
        )
        draw_modulations(kind, self.seed, 0, 0, self.n_modes, self.scale, self.coupling)  # checks
        self._model: Any = None
        self._val: list[Batch] | None = None
        self.device = torch.device("cpu")
        self.rank, self.world_size = 0, 1

    @classmethod
    def from_optical_params(
        cls, optical_params: Mapping[str, Any], kind: str, n_modes: int, **kwargs: Any
    ) -> SimulatorSource:
        """A source rendering with the optics recorded in a model or dataset.

        Parameters
        ----------
        optical_params
            ``{"optics": {"params": ..., "imperfections": ...}, "camera": ..., "sample": ...,
            "scale": ..., "coupling": ...}`` as in :attr:`ModelSpec.optical_params` (from a
            store's attributes or a :class:`SimulatorSource`); missing parts take defaults.
        kind, n_modes
            Dataset kind and modes per path.
        **kwargs
            Other constructor arguments (``seed``, ``val_size``...); they override the recorded
            ``scale`` and ``coupling``.
        """
        from napari_reflao.optics import (
            CameraModel,
            Imperfections,
            OpticalParams,
            Registration,
            Sample,
        )

        d = dict(optical_params)
        optics = d.get("optics") or {}
        built: dict[str, Any] = {}
        if optics.get("params"):
            params = _unplain(dict(optics["params"]))
            params["defocus_planes_rad"] = tuple(params["defocus_planes_rad"])
            built["params"] = OpticalParams(**params)
        if optics.get("imperfections"):
            imp = _unplain(dict(optics["imperfections"]))
            for k in ("exc_registration", "det_registration"):
                if k in imp:
                    imp[k] = Registration(**imp[k])
            built["imperfections"] = Imperfections(**imp)
        if d.get("camera"):
            built["camera"] = CameraModel(**_unplain(dict(d["camera"])))
        if d.get("sample"):
            sample = _unplain(dict(d["sample"]))
            sample["guide_star_um"] = tuple(sample.get("guide_star_um", (0.0, 0.0)))
            built["sample"] = Sample(**sample)
        for k in ("scale", "coupling"):
            if d.get(k) is not None:
                built[k] = float(d[k])
        built.update(kwargs)
        return cls(kind, n_modes, **built)

    def describe(self) -> dict[str, Any]:
        """Everything that defines the stream (plain JSON)."""
        return {
            "source": "simulator", "kind": self.kind, "n_modes": self.n_modes,
            "seed": self.seed, "val_size": self.val_size, "input_shape": list(self.input_shape),
            **self.optical_params(),
        }

    def optical_params(self) -> dict[str, Any]:
        """Optics, camera, sample and recipe of the stream, as plain data.

        The keys are those a dataset store records: ``optics`` (``params``, ``imperfections``),
        ``camera``, ``sample``, ``scale``, ``coupling``.
        """
        return {
            "optics": {
                "params": to_plain(self.params),
                "imperfections": to_plain(self.imperfections),
            },
            "camera": to_plain(self.camera),
            "sample": to_plain(self.sample),
            "scale": self.scale,
            "coupling": self.coupling,
        }

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Build the torch forward model on ``device``."""
        from napari_reflao.optics import ForwardModel

        self.device = torch.device(device)
        self.rank, self.world_size = rank, world_size
        self._model = ForwardModel(
            self.params, self.imperfections, self.n_modes, backend="torch", device=self.device
        )
        self._val = None

    def train_steps(self, batch_size: int) -> int | None:
        """``None``: the stream is endless."""
        return None

    def render(self, start: int, count: int) -> Batch:
        """Samples ``start .. start + count - 1`` of the stream: (uint8 tensor, float32 tensor)."""
        if self._model is None:
            self.setup(self.device, self.rank, self.world_size)
        images, coeffs = [], []
        for s in range(start, start + count, self.render_batch):
            n = min(self.render_batch, start + count - s)
            c = draw_modulations(
                self.kind, self.seed, s, n, self.n_modes, self.scale, self.coupling
            )
            stacks = self._model.stacks(
                c[:, 0], c[:, 1], self.sample, self.camera, rng=[self.seed, s]
            )
            images.append(stacks)
            coeffs.append(torch.as_tensor(c, dtype=torch.float32, device=self.device))
        return torch.cat(images), torch.cat(coeffs)

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches of global steps ``global_step .. global_step + n_steps - 1`` of this rank."""
        for g in range(global_step, global_step + n_steps):
            start = self.val_size + (g * self.world_size + self.rank) * batch_size
            yield self.render(start, batch_size)

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The share of samples ``0 .. val_size - 1`` of this rank (rendered once)."""
        if self._val is None:
            per = math.ceil(self.val_size / self.world_size)
            lo = min(self.rank * per, self.val_size)
            hi = min(lo + per, self.val_size)
            self._val = [self.render(s, min(batch_size, hi - s)) for s in range(lo, hi, batch_size)]
        return iter(self._val)


# ----------------------------------------------------------------------------- loss / targets
def output_targets(coefficients: torch.Tensor, spec: ModelSpec) -> torch.Tensor:
    """Network targets ``(B, len(outputs) * J)`` from ``(B, 2, J)`` coefficients (radians)."""
    rows = [("exc", "det").index(o) for o in spec.outputs]
    return coefficients[:, rows, :].reshape(coefficients.shape[0], -1)


def _mode_mask(spec: ModelSpec, device: torch.device) -> torch.Tensor:
    """1 for the Z2..ZJ columns of every output path, 0 for piston."""
    m = torch.ones(len(spec.outputs), spec.n_modes, device=device)
    m[:, 0] = 0.0
    return m.reshape(-1)


# ----------------------------------------------------------------------------- checkpoints
def _flatten(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """JSON skeleton of ``obj`` with its tensors moved to ``tensors`` (no pickling)."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {"__dict__": [[k, _flatten(v, f"{prefix}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        tag = "__tuple__" if isinstance(obj, tuple) else "__list__"
        return {tag: [_flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a checkpoint")


def _unflatten(obj: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__dict__" in obj:
            return {k: _unflatten(v, tensors) for k, v in obj["__dict__"]}
        if "__tuple__" in obj:
            return tuple(_unflatten(v, tensors) for v in obj["__tuple__"])
        if "__list__" in obj:
            return [_unflatten(v, tensors) for v in obj["__list__"]]
        if "__float__" in obj:
            return float(obj["__float__"])
    return obj


def _tensor_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k]
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode() + str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _save_checkpoint(
    path: Path, model: nn.Module, opt: torch.optim.Optimizer, meta: dict[str, Any],
    ema: nn.Module | None = None,
) -> None:
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    for prefix, module in (("model", model), ("ema", ema)):
        if module is not None:
            tensors.update({
                f"{prefix}.{k}": v.detach().cpu().contiguous().clone()
                for k, v in module.state_dict().items()
            })
    optim_tensors: dict[str, torch.Tensor] = {}
    meta = dict(meta, optimizer=_flatten(opt.state_dict(), "optim", optim_tensors))
    tensors.update(optim_tensors)
    meta["tensors_sha256"] = _tensor_digest(tensors)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={_CKPT_KEY: json.dumps(meta, allow_nan=False)})
    os.replace(tmp, path)  # atomic: a crash leaves the previous checkpoint intact


def load_checkpoint(
    path: str | os.PathLike[str],
) -> tuple[dict[str, Any], dict[str, torch.Tensor], Any]:
    """Read a training checkpoint without unpickling anything.

    Parameters
    ----------
    path
        ``OUT/checkpoint.safetensors`` (or the run directory ``OUT``).

    Returns
    -------
    (meta, model_state, optimizer_state)
        JSON metadata (counters, config, data description, model spec), the model's
        ``state_dict`` and the optimizer's ``state_dict``. ``meta["ema_state"]`` is the
        ``state_dict`` of the weight average (:attr:`TrainConfig.ema_decay`), or ``None``.

    Raises
    ------
    CheckpointError
        Missing, truncated or corrupted file.
    """
    from safetensors import SafetensorError, safe_open

    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_FILE
    if not p.is_file():
        raise CheckpointError(f"no checkpoint at {p}")
    try:
        with safe_open(str(p), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"{p} is not a readable checkpoint (truncated?): {exc}") from None
    try:
        meta = json.loads(header[_CKPT_KEY])
    except (KeyError, json.JSONDecodeError):
        raise CheckpointError(f"{p} carries no napari-reflao checkpoint metadata") from None
    if meta.get("format") != _CKPT_FORMAT or meta.get("format_version", 99) > _CKPT_VERSION:
        raise CheckpointError(f"{p}: unsupported checkpoint format {meta.get('format')!r}")
    if _tensor_digest(tensors) != meta.get("tensors_sha256"):
        raise CheckpointError(f"{p}: the tensors do not match their recorded digest (corrupted)")
    model_state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    optim_state = _unflatten(meta.pop("optimizer"), tensors)
    meta["ema_state"] = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")} or None
    return meta, model_state, optim_state


# ----------------------------------------------------------------------------- distributed
@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    created: bool = False
    backend: str | None = None

    @property
    def active(self) -> bool:
        return self.world_size > 1


def _init_distributed(device_pref: str | None) -> _Dist:
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    created = False
    if world > 1 and not dist.is_initialized():
        wants_cuda = device_pref is None or device_pref.startswith("cuda")
        use_cuda = torch.cuda.is_available() and wants_cuda
        if use_cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl" if use_cuda else "gloo")
        created = True
    if dist.is_available() and dist.is_initialized():
        return _Dist(
            dist.get_rank(), dist.get_world_size(), local_rank, created, dist.get_backend()
        )
    return _Dist()


def _pick_device(pref: str | None, d: _Dist) -> torch.device:
    if pref is not None:
        dev = torch.device(pref)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", d.local_rank)
        return dev
    if torch.cuda.is_available():
        return torch.device("cuda", d.local_rank)
    return torch.device("cpu")


def _all_sum(values: list[float], d: _Dist, device: torch.device) -> list[float]:
    if not d.active:
        return values
    import torch.distributed as dist

    dev = device if d.backend == "nccl" else torch.device("cpu")
    t = torch.tensor(values, dtype=torch.float64, device=dev)
    dist.all_reduce(t)
    return [float(v) for v in t.cpu()]


def _barrier(d: _Dist) -> None:
    if d.active:
        import torch.distributed as dist

        dist.barrier()


def _sync_buffers(model: nn.Module, d: _Dist) -> None:
    """Give every process the buffers (batch-norm statistics) of rank 0.

    DDP does so before each forward pass; after the last step of an epoch they differ.
    """
    if not d.active:
        return
    import torch.distributed as dist

    for b in model.buffers():
        dist.broadcast(b, src=0)


def _step_seed(seed: int, rank: int, global_step: int) -> int:
    ss = np.random.SeedSequence([seed, 0xD50, rank, global_step])
    return int(ss.generate_state(1, np.uint64)[0] >> 1)


# ----------------------------------------------------------------------------- the loop
_RESUME_KEYS = (
    "preset", "architecture", "arch_options", "batch_size", "lr", "betas", "eps", "weight_decay",
    "loss", "seed", "steps_per_epoch", "min_delta_rad",
)


def _without_path(d: Mapping[str, Any]) -> dict[str, Any]:
    """A data description without its location (a store may move between machines)."""
    return {k: v for k, v in d.items() if k != "path"}


class _Prefetcher:
    """Iterate ``source`` in a daemon thread, ``depth`` items ahead, in order.

    Exceptions of the source are re-raised in the consumer; closing the prefetcher (or
    dropping it) stops the thread after the item in flight.
    """

    _END = object()

    def __init__(self, source: Iterator[Any], depth: int) -> None:
        import queue
        import threading

        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._source = source
        self._thread = threading.Thread(target=self._run, daemon=True, name="reflao-prefetch")
        self._thread.start()

    def _run(self) -> None:
        import queue

        try:
            for item in self._source:
                while not self._stop.is_set():
                    try:
                        self._queue.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
            self._queue.put((self._END, None))
        except BaseException as exc:  # handed to the consumer
            self._queue.put((self._END, exc))

    def __iter__(self) -> _Prefetcher:
        return self

    def __next__(self) -> Any:
        item, exc = self._queue.get()
        if exc is not None:
            raise exc
        if item is self._END:
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop the background thread."""
        self._stop.set()

    def __del__(self) -> None:
        self._stop.set()


def _prefetched(source: Iterator[Any], depth: int) -> Iterator[Any]:
    if depth < 1:
        yield from source
        return
    pf = _Prefetcher(iter(source), depth)
    try:
        yield from pf
    finally:
        pf.close()


def _bf16_is_native(device: torch.device) -> bool:
    """Whether ``device`` has bfloat16 arithmetic in hardware (else autocast emulates it)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        native = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
        return bool(torch.backends.mkldnn.is_available() and native())
    return True  # mps and others: let torch decide


def _ema_pairs(ema: nn.Module, model: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(average, live) tensor pairs of two modules of one architecture, in place-updatable."""
    live = model.state_dict(keep_vars=True)
    return [(v.data, live[k].data) for k, v in ema.state_dict(keep_vars=True).items()]


@torch.no_grad()
def _ema_update(pairs: list[tuple[torch.Tensor, torch.Tensor]], decay: float) -> None:
    """``avg = decay * avg + (1 - decay) * live`` for float tensors; counters are copied."""
    for avg, live in pairs:
        if avg.is_floating_point():
            avg.lerp_(live, 1.0 - decay)
        else:
            avg.copy_(live)


def _best(state: Mapping[str, Any]) -> float:
    b = state["best_val_mae_rad"]
    return math.inf if b is None else float(b)


def _validate(
    model: nn.Module, data: DataSource, spec: ModelSpec, batch_size: int, d: _Dist,
    device: torch.device,
) -> tuple[float, dict[str, float]]:
    """Validation MAE (radians) over modes Z2..ZJ, overall and per output path."""
    model.eval()
    j, n_paths = spec.n_modes, len(spec.outputs)
    sums = [0.0] * n_paths
    count = 0.0
    with torch.no_grad():
        for images, coeffs in data.val_batches(batch_size):
            x = normalise_input(images, spec, device)
            y = output_targets(torch.as_tensor(coeffs, device=device), spec).float()
            err = (model(x).float() - y).abs().reshape(-1, n_paths, j)[:, :, 1:]
            for p in range(n_paths):
                sums[p] += float(err[:, p].sum(dtype=torch.float64))
            count += err.shape[0] * (j - 1)
    totals = _all_sum([*sums, count], d, device)
    count = totals[-1]
    if count == 0:
        raise ValueError("the validation set is empty")
    by_path = {o: totals[p] / count for p, o in enumerate(spec.outputs)}
    return sum(totals[:-1]) / (count * n_paths), by_path


def train(
    config: TrainConfig,
    data: DataSource,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
) -> Iterator[TrainingEvent]:
    """Train a network; a generator of progress events.

    Parameters
    ----------
    config
        Optimisation settings (:class:`TrainConfig`).
    data
        Training and validation samples (:class:`StoreSource`, :class:`SimulatorSource`,
        :class:`ArraySource` or anything following :class:`DataSource`); its kind must be the
        preset's.
    out_dir
        Run directory (checkpoint, best model, history).
    resume
        Continue the run in ``out_dir`` from its checkpoint. Without it, an existing checkpoint
        is refused (never overwritten).

    Yields
    ------
    StepProgress, EpochProgress, TrainingDone
        See the event classes; losses in radians.

    Raises
    ------
    ValueError
        Mismatched data kind, too little data, or (as :class:`CheckpointError`) a checkpoint
        that is missing, corrupted or from a different configuration.
    """
    dist_ctx = _init_distributed(config.device)
    try:
        yield from _train(config, data, Path(out_dir), resume, dist_ctx)
    finally:
        if dist_ctx.created:
            import torch.distributed as dist

            dist.destroy_process_group()


def init_lineage(name_or_path: str) -> dict[str, Any]:
    """What a fine-tuning run started from: the model's name or path and its own training record.

    The record (``model.json``'s ``training``) carries its own ``init`` when that model was
    fine-tuned in turn, so a model file documents its whole chain of training runs.
    """
    from napari_reflao.network import load_model

    return _lineage(name_or_path, load_model(name_or_path)[1])


def _lineage(name_or_path: str, init_spec: ModelSpec) -> dict[str, Any]:
    return {"model": str(name_or_path), "preset": init_spec.preset,
            "metrics": dict(init_spec.metrics or {}), "training": init_spec.training}


def _initial_weights(
    name_or_path: str, spec: ModelSpec
) -> tuple[dict[str, torch.Tensor], ModelSpec]:
    """The state dict and spec of the model ``name_or_path``, checked against ``spec``."""
    from napari_reflao.network import load_model

    module, init_spec = load_model(name_or_path)  # raises ModelFileError on a bad file
    mismatch = [
        f"{name} {getattr(init_spec, name)!r} (this run: {getattr(spec, name)!r})"
        for name in ("architecture", "kind", "outputs", "n_modes", "input_shape", "arch_options")
        if getattr(init_spec, name) != getattr(spec, name)
    ]
    if mismatch:
        raise ValueError(
            f"cannot start from {name_or_path}: it has " + ", ".join(mismatch)
            + "; choose a model trained with the same preset, architecture and modes"
        )
    return module.state_dict(), init_spec


def _train(
    config: TrainConfig, data: DataSource, out: Path, resume: bool, d: _Dist
) -> Iterator[TrainingEvent]:
    preset = PRESETS[config.preset]
    if data.kind != preset.kind:
        raise ValueError(
            f"preset {config.preset} trains on {preset.kind!r} data but the data are {data.kind!r}"
        )
    device = _pick_device(config.device, d)
    ckpt_path = out / CHECKPOINT_FILE
    torch.manual_seed(config.seed)
    spec = spec_for_preset(
        config.preset,
        n_modes=data.n_modes,
        architecture=config.architecture,
        input_shape=data.input_shape,
        arch_options=dict(config.arch_options),
        optical_params=data.optical_params(),
    )
    # channels-last is the layout oneDNN and cuDNN convolve fastest (CPU: +11 % in float32,
    # +21 % in bfloat16 for the paper CNN); the saved tensors are made contiguous again
    model = build_from_spec(spec).to(device, memory_format=torch.channels_last)
    opt = torch.optim.Adam(
        model.parameters(), lr=config.lr, betas=config.betas, eps=config.eps,
        weight_decay=config.weight_decay,
    )
    state: dict[str, Any] = {
        "epoch": 0, "step": 0, "global_step": 0, "best_val_mae_rad": None,
        "bad_epochs": 0, "stopped_early": False, "loss_sum": 0.0, "loss_count": 0,
        "history": [],
    }
    lineage: dict[str, Any] | None = None  # the model this run started from, if any
    ema_state: dict[str, torch.Tensor] | None = None
    if resume:
        meta, model_state, optim_state = load_checkpoint(ckpt_path)
        old = meta["config"]
        new = config.to_dict()
        diff = [k for k in _RESUME_KEYS if old.get(k) != new.get(k)]
        if diff:
            raise CheckpointError(
                f"the checkpoint in {out} was written with a different configuration "
                f"({', '.join(f'{k}: {old.get(k)!r} -> {new.get(k)!r}' for k in diff)})"
            )
        if _without_path(meta["data"]) != _without_path(data.describe()):
            raise CheckpointError(f"the checkpoint in {out} was trained on different data")
        if meta["world_size"] != d.world_size:
            raise CheckpointError(
                f"the checkpoint in {out} was written by {meta['world_size']} processes; resume "
                f"with the same number (got {d.world_size}) to continue the same sample order"
            )
        model.load_state_dict(model_state)
        opt.load_state_dict(optim_state)
        ema_state = meta["ema_state"]
        state.update(meta["state"])
        lineage = meta.get("init")
        # patience may change on resume: a stopped run goes on when it is raised
        state["stopped_early"] = (
            config.patience is not None and state["bad_epochs"] >= config.patience
        )
    elif ckpt_path.exists():
        raise CheckpointError(
            f"{out} already holds a training run; pass resume=True (--resume) to continue it or "
            "choose another output directory"
        )
    elif config.init_from is not None:
        weights, init_spec = _initial_weights(config.init_from, spec)
        model.load_state_dict(weights)
        lineage = _lineage(config.init_from, init_spec)
    if lineage is None and config.init_from is not None:  # a checkpoint from before lineage
        try:
            lineage = init_lineage(config.init_from)
        except (OSError, ValueError) as err:  # e.g. the start model is gone by now
            lineage = {"model": config.init_from, "training": None, "unreadable": str(err)}
    ema: nn.Module | None = None  # the weight average (TrainConfig.ema_decay)
    if config.ema_decay is not None:
        import copy

        ema = copy.deepcopy(model).eval().requires_grad_(False)
        if ema_state is not None:
            ema.load_state_dict(ema_state)
        ema_pairs = _ema_pairs(ema, model)
    evaluated = model if ema is None else ema  # what is validated, saved and returned
    # the training forward pass: bfloat16 autocast, or nothing
    autocast = (
        functools.partial(torch.autocast, device.type, dtype=torch.bfloat16)
        if config.precision == "bfloat16" else contextlib.nullcontext
    )
    if config.precision == "bfloat16" and not _bf16_is_native(device):
        import warnings

        warnings.warn(
            f"precision='bfloat16' on {device}, which has no native bfloat16 arithmetic: "
            "training will be slower than in float32", RuntimeWarning, stacklevel=3,
        )
    if d.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    _barrier(d)

    data.setup(device, d.rank, d.world_size)
    finite = data.train_steps(config.batch_size)
    if finite is not None and finite < 1:
        raise ValueError(
            f"too few training samples for batch size {config.batch_size} x {d.world_size} "
            "process(es); use a smaller --batch-size or more data"
        )
    steps = config.steps_per_epoch or finite or DEFAULT_STREAM_STEPS
    if finite is not None:
        steps = min(steps, finite)
    val_bs = config.val_batch_size or config.batch_size
    mask = _mode_mask(spec, device)
    mask_sum = float(mask.sum())

    net: nn.Module = model
    if d.active:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        net = DistributedDataParallel(model, device_ids=ids)

    def checkpoint_meta() -> dict[str, Any]:
        return {
            "format": _CKPT_FORMAT, "format_version": _CKPT_VERSION, "state": dict(state),
            "config": config.to_dict(), "data": data.describe(), "spec": spec.to_dict(),
            "world_size": d.world_size, "software_version": __version__,
            "rng": "torch.manual_seed(SeedSequence([seed, 0xD50, rank, global_step])) every step",
            **({} if lineage is None else {"init": lineage}),
        }

    def provenance() -> dict[str, Any]:
        return {
            **({} if lineage is None else {"init": lineage}),
            "config": config.to_dict(), "data": data.describe(), "epochs_completed": state["epoch"],
            "global_step": state["global_step"], "world_size": d.world_size,
            "device": device.type, "software_version": __version__,
            "torch_version": torch.__version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }

    while state["epoch"] < config.epochs and not state["stopped_early"]:
        epoch = state["epoch"]
        lr = config.lr_at(epoch)
        for group in opt.param_groups:
            group["lr"] = lr
        net.train()
        t0, done = time.perf_counter(), 0
        batches = _prefetched(data.train_batches(
            epoch, state["step"], steps - state["step"], state["global_step"], config.batch_size
        ), config.prefetch)
        for images, coeffs in batches:
            torch.manual_seed(_step_seed(config.seed, d.rank, state["global_step"]))
            x = normalise_input(images, spec, device).contiguous(
                memory_format=torch.channels_last
            )
            y = output_targets(torch.as_tensor(coeffs, device=device), spec).float()
            with autocast():
                pred = net(x)
            diff = pred.float() - y
            per = diff.abs() if config.loss == "mae" else diff.square()
            loss = (per * mask).sum() / (mask_sum * diff.shape[0])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                _ema_update(ema_pairs, config.ema_decay)  # type: ignore[arg-type]
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(
                    f"the training loss became {value} at step {state['global_step']}; "
                    "lower the learning rate"
                )
            done += x.shape[0]
            state["loss_sum"] += value
            state["loss_count"] += 1
            state["step"] += 1
            state["global_step"] += 1
            k = config.checkpoint_every_steps
            ckpt = bool(k) and state["global_step"] % k == 0 and state["step"] < steps  # type: ignore[operator]
            if ckpt:
                if d.rank == 0:
                    _save_checkpoint(ckpt_path, model, opt, checkpoint_meta(), ema)
                _barrier(d)
            rate = done * d.world_size / max(time.perf_counter() - t0, 1e-9)
            yield StepProgress(
                epoch, state["global_step"], state["step"], steps, value, rate, ckpt
            )
        rate = done * d.world_size / max(time.perf_counter() - t0, 1e-9)
        _sync_buffers(model, d)
        if ema is not None:
            _sync_buffers(ema, d)
        loss_sum, loss_count = _all_sum([state["loss_sum"], float(state["loss_count"])], d, device)
        train_loss = loss_sum / max(loss_count, 1.0)
        val, by_path = _validate(evaluated, data, spec, val_bs, d, device)
        best = state["best_val_mae_rad"]
        improved = best is None or val < best - config.min_delta_rad
        state["history"].append({
            "epoch": epoch, "global_step": state["global_step"], "lr": lr,
            "train_loss": train_loss, "val_mae_rad": val,
            **{f"val_mae_{k}_rad": v for k, v in by_path.items()},
        })
        state.update(epoch=epoch + 1, step=0, loss_sum=0.0, loss_count=0)
        if improved:
            state["best_val_mae_rad"] = val
            state["bad_epochs"] = 0
        else:
            state["bad_epochs"] += 1
        if config.patience is not None and state["bad_epochs"] >= config.patience:
            state["stopped_early"] = True
        if d.rank == 0:
            if improved:
                metrics = {
                    "val_mae_rad": val, **{f"val_mae_{k}_rad": v for k, v in by_path.items()},
                    "train_loss": train_loss, "epoch": epoch,
                }
                best_spec = spec.with_(training=provenance(), metrics=metrics)
                save_model(evaluated, best_spec, out / MODEL_DIR)
            (out / HISTORY_FILE).write_text(json.dumps(state["history"], indent=1) + "\n")
            _save_checkpoint(ckpt_path, model, opt, checkpoint_meta(), ema)
        _barrier(d)
        yield EpochProgress(
            epoch, state["global_step"], config.epochs, train_loss, val, by_path,
            _best(state), improved, rate, state["stopped_early"],
        )
    yield TrainingDone(
        max(state["epoch"] - 1, 0), state["global_step"], state["epoch"],
        _best(state), state["stopped_early"], str(out / MODEL_DIR), str(ckpt_path),
        list(state["history"]), evaluated,
    )
