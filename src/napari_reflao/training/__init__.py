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

Import from here, not from the underscore modules: ``_config`` (:class:`TrainConfig`),
``_events``, ``_sources`` (the protocol and the finite sources), ``_simulator_source``,
``_checkpoint``, ``_start`` (resume and fine-tuning starts), ``_distributed``, ``_objective``
(targets, loss, validation), ``_precision``, ``_weight_average``, ``_prefetch``, ``_loop`` and
``_uncertainty`` (a calibrated variance head for a trained network,
:func:`train_uncertainty`).
"""

from __future__ import annotations

from napari_reflao.training._checkpoint import CHECKPOINT_FILE, CheckpointError, load_checkpoint
from napari_reflao.training._config import DEFAULT_STREAM_STEPS, PRECISIONS, TrainConfig
from napari_reflao.training._events import (
    EpochProgress,
    StepProgress,
    TrainingDone,
    TrainingEvent,
)
from napari_reflao.training._loop import train
from napari_reflao.training._objective import output_targets
from napari_reflao.training._simulator_source import SimulatorSource
from napari_reflao.training._sources import ArraySource, DataSource, StoreSource
from napari_reflao.training._uncertainty import UncertaintyConfig, train_uncertainty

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
    "UncertaintyConfig",
    "load_checkpoint",
    "output_targets",
    "train",
    "train_uncertainty",
]
