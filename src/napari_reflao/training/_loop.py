"""The training loop: :func:`train`, a generator of progress events, and the run it drives."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from napari_reflao import __version__
from napari_reflao._util import atomic_write_text
from napari_reflao.network import (
    PRESETS,
    build_from_spec,
    normalise_input,
    save_model,
    spec_for_preset,
)
from napari_reflao.training._checkpoint import CHECKPOINT_FILE, _save_checkpoint
from napari_reflao.training._config import DEFAULT_STREAM_STEPS
from napari_reflao.training._distributed import (
    _all_sum,
    _barrier,
    _init_distributed,
    _pick_device,
    _shutdown_distributed,
    _sync_buffers,
)
from napari_reflao.training._events import EpochProgress, StepProgress, TrainingDone
from napari_reflao.training._objective import _loss, _mode_mask, _validate, output_targets
from napari_reflao.training._precision import _autocast
from napari_reflao.training._prefetch import _prefetched
from napari_reflao.training._start import _starting_point
from napari_reflao.training._weight_average import _WeightAverage

if TYPE_CHECKING:
    import os
    from collections.abc import Callable, Generator, Iterator, Mapping
    from contextlib import AbstractContextManager

    from torch import nn

    from napari_reflao.network import ModelSpec
    from napari_reflao.training._config import TrainConfig
    from napari_reflao.training._distributed import _Dist
    from napari_reflao.training._events import TrainingEvent
    from napari_reflao.training._sources import DataSource

MODEL_DIR = "model"
HISTORY_FILE = "history.json"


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
        _shutdown_distributed(dist_ctx)


def _train(
    config: TrainConfig, data: DataSource, out: Path, resume: bool, d: _Dist
) -> Iterator[TrainingEvent]:
    run = _prepare(config, data, out, resume, d)
    while run.state["epoch"] < config.epochs and not run.state["stopped_early"]:
        epoch = run.state["epoch"]
        lr = config.lr_at(epoch)
        rate = yield from run.train_epoch(epoch, lr)
        yield run.end_epoch(epoch, lr, rate)
    yield run.done()


def _prepare(
    config: TrainConfig, data: DataSource, out: Path, resume: bool, d: _Dist
) -> _Run:
    """Build the network and optimiser, load the starting point, set up the data."""
    preset = PRESETS[config.preset]
    if data.kind != preset.kind:
        raise ValueError(
            f"preset {config.preset} trains on {preset.kind!r} data but the data are {data.kind!r}"
        )
    device = _pick_device(config.device, d)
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
    model = build_from_spec(spec).to(  # type: ignore[call-overload]  # stubs lack memory_format
        device, memory_format=torch.channels_last
    )
    opt = torch.optim.Adam(
        model.parameters(), lr=config.lr, betas=config.betas, eps=config.eps,
        weight_decay=config.weight_decay,
    )
    state, lineage, ema_state = _starting_point(config, data, out, resume, d, model, opt, spec)
    ema: _WeightAverage | None = None
    if config.ema_decay is not None:
        ema = _WeightAverage(model, config.ema_decay, ema_state)
    # the warning points at the code that iterates train(): past _prepare, _train and train
    autocast = _autocast(config.precision, device, stacklevel=4)
    if d.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    _barrier(d)

    data.setup(device, d.rank, d.world_size)
    steps = _steps_per_epoch(config, data, d)
    net: nn.Module = model
    if d.active:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        net = DistributedDataParallel(model, device_ids=ids)
    return _Run(
        config, data, out, d, device, spec, model, net, opt, ema, autocast, steps, state, lineage
    )


def _steps_per_epoch(config: TrainConfig, data: DataSource, d: _Dist) -> int:
    """The config's steps per epoch, or one pass, capped at one pass over a finite source."""
    finite = data.train_steps(config.batch_size)
    if finite is not None and finite < 1:
        raise ValueError(
            f"too few training samples for batch size {config.batch_size} x {d.world_size} "
            "process(es); use a smaller --batch-size or more data"
        )
    steps = config.steps_per_epoch or finite or DEFAULT_STREAM_STEPS
    if finite is not None:
        steps = min(steps, finite)
    return steps


def _step_seed(seed: int, rank: int, global_step: int) -> int:
    """The seed of the dropout draws of ``global_step`` on ``rank`` (the checkpoint's ``rng``)."""
    ss = np.random.SeedSequence([seed, 0xD50, rank, global_step])
    return int(ss.generate_state(1, np.uint64)[0] >> 1)


def _best(state: Mapping[str, Any]) -> float:
    b = state["best_val_mae_rad"]
    return math.inf if b is None else float(b)


@dataclass
class _Run:
    """A run in progress: what it trains, on what, where; ``state`` is what checkpoints keep."""

    config: TrainConfig
    data: DataSource
    out: Path
    d: _Dist
    device: torch.device
    spec: ModelSpec
    model: nn.Module
    net: nn.Module  # what the steps call: ``model`` or its DistributedDataParallel wrapper
    opt: torch.optim.Optimizer
    ema: _WeightAverage | None
    autocast: Callable[[], AbstractContextManager[Any]]
    steps: int  # per epoch
    state: dict[str, Any]
    lineage: dict[str, Any] | None  # the model this run started from, if any
    evaluated: nn.Module = field(init=False)  # what is validated, saved and returned
    mask: torch.Tensor = field(init=False)
    mask_sum: float = field(init=False)

    def __post_init__(self) -> None:
        self.evaluated = self.model if self.ema is None else self.ema.module
        self.mask = _mode_mask(self.spec, self.device)
        self.mask_sum = float(self.mask.sum())

    @property
    def checkpoint_path(self) -> Path:
        return self.out / CHECKPOINT_FILE

    def train_epoch(self, epoch: int, lr: float) -> Generator[StepProgress, None, float]:
        """The steps of ``epoch`` still to do; returns the throughput (samples/s, all processes)."""
        config, state, d = self.config, self.state, self.d
        for group in self.opt.param_groups:
            group["lr"] = lr
        self.net.train()
        t0, done = time.perf_counter(), 0
        batches = _prefetched(self.data.train_batches(
            epoch, state["step"], self.steps - state["step"], state["global_step"],
            config.batch_size,
        ), config.prefetch)
        for images, coeffs in batches:
            value, n = self._step(images, coeffs)
            done += n
            state["loss_sum"] += value
            state["loss_count"] += 1
            state["step"] += 1
            state["global_step"] += 1
            k = config.checkpoint_every_steps
            ckpt = bool(k) and state["global_step"] % k == 0 and state["step"] < self.steps  # type: ignore[operator]
            if ckpt:
                if d.rank == 0:
                    self._save_checkpoint()
                _barrier(d)
            rate = done * d.world_size / max(time.perf_counter() - t0, 1e-9)
            yield StepProgress(
                epoch, state["global_step"], state["step"], self.steps, value, rate, ckpt
            )
        return done * d.world_size / max(time.perf_counter() - t0, 1e-9)

    def _step(self, images: Any, coeffs: Any) -> tuple[float, int]:
        """One optimisation step (and weight-average update); the batch's loss and size."""
        torch.manual_seed(_step_seed(self.config.seed, self.d.rank, self.state["global_step"]))
        x = normalise_input(images, self.spec, self.device).contiguous(
            memory_format=torch.channels_last
        )
        y = output_targets(torch.as_tensor(coeffs, device=self.device), self.spec).float()
        with self.autocast():
            pred = self.net(x)
        loss = _loss(pred, y, self.mask, self.mask_sum, self.config.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.ema is not None:
            self.ema.update()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(
                f"the training loss became {value} at step {self.state['global_step']}; "
                "lower the learning rate"
            )
        return value, x.shape[0]

    def end_epoch(self, epoch: int, lr: float, rate: float) -> EpochProgress:
        """Validate; record the epoch, update early stopping; rank 0 writes the run's files."""
        config, state, d = self.config, self.state, self.d
        _sync_buffers(self.model, d)
        if self.ema is not None:
            _sync_buffers(self.ema.module, d)
        loss_sum, loss_count = _all_sum(
            [state["loss_sum"], float(state["loss_count"])], d, self.device
        )
        train_loss = loss_sum / max(loss_count, 1.0)
        val_bs = config.val_batch_size or config.batch_size
        val, by_path = _validate(self.evaluated, self.data, self.spec, val_bs, d, self.device)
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
                best_spec = self.spec.with_(training=self._provenance(), metrics=metrics)
                save_model(self.evaluated, best_spec, self.out / MODEL_DIR)
            history = json.dumps(state["history"], indent=1) + "\n"
            atomic_write_text(self.out / HISTORY_FILE, history)
            self._save_checkpoint()
        _barrier(d)
        return EpochProgress(
            epoch, state["global_step"], config.epochs, train_loss, val, by_path,
            _best(state), improved, rate, state["stopped_early"],
        )

    def done(self) -> TrainingDone:
        """The final event (the epoch index of the last epoch trained)."""
        state = self.state
        return TrainingDone(
            max(state["epoch"] - 1, 0), state["global_step"], state["epoch"],
            _best(state), state["stopped_early"], str(self.out / MODEL_DIR),
            str(self.checkpoint_path), list(state["history"]), self.evaluated,
        )

    def _save_checkpoint(self) -> None:
        meta = {
            "state": dict(self.state), "config": self.config.to_dict(),
            "data": self.data.describe(), "spec": self.spec.to_dict(),
            "world_size": self.d.world_size, "software_version": __version__,
            "rng": "torch.manual_seed(SeedSequence([seed, 0xD50, rank, global_step])) every step",
            **({} if self.lineage is None else {"init": self.lineage}),
        }
        ema = None if self.ema is None else self.ema.module
        _save_checkpoint(self.checkpoint_path, self.model, self.opt, meta, ema)

    def _provenance(self) -> dict[str, Any]:
        """The training record a saved model carries (``model.json``'s ``training``)."""
        return {
            **({} if self.lineage is None else {"init": self.lineage}),
            "config": self.config.to_dict(), "data": self.data.describe(),
            "epochs_completed": self.state["epoch"], "global_step": self.state["global_step"],
            "world_size": self.d.world_size, "device": self.device.type,
            "software_version": __version__, "torch_version": torch.__version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
