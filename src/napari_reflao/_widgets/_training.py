"""Training: train a network on a dataset store with a live loss curve; cancel, resume."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from napari_reflao._forms import training_params
from napari_reflao._widgets._base import ResumableWidget
from napari_reflao._widgets._common import gui_slot, status_label, wrap_path
from napari_reflao._widgets._form import progress_bar, reset_progress, set_progress
from napari_reflao._widgets._plots import LossCanvas
from napari_reflao._widgets._tasks import show_failure
from napari_reflao.network.spec import PRESET_KINDS

if TYPE_CHECKING:
    from napari_reflao._widgets._tasks import Task

__all__ = ["TrainingWidget"]


class TrainingWidget(ResumableWidget):
    """Train Network 1, 2 or 3 on a dataset store (``napari_reflao.training.train``).

    The loss of every optimisation step and the validation MAE of every epoch (radians) are
    plotted as they come. The run directory holds the checkpoint (*Resume* continues exactly
    where a cancelled or finished run stopped; raise *Epochs* to go on), the best model and the
    history. A finished model becomes the Correction widget's default.
    """

    def _build(self) -> None:
        self.params = self.form(training_params(), "training")
        if self.rig.last_dataset:  # generated in this session: newer than the remembered one
            self.params.set("dataset", self.rig.last_dataset)
        self.add(self.params)
        self._run_buttons("Train", self.train,
                          "continue the run in the run folder from its checkpoint")
        self.progress = progress_bar("epoch %v / %m")
        self.step_progress = progress_bar("step %v / %m")
        self.plot = LossCanvas(self)
        self.status = status_label()
        self.result: Any = None
        self.add(self.progress, self.step_progress)
        self.add(self.plot, stretch=1)
        self.add(self.status)

        self.params.dataset.changed.connect(self._dataset_changed)
        self.params.preset.changed.connect(self._default_output)
        self.params.architecture.changed.connect(self._default_output)
        self.connect_signal(self.rig.dataset_ready, self._on_dataset_ready)
        if not self.params.text("out"):
            self._default_output()
        if self.params.text("dataset"):
            self._dataset_changed()

    # ------------------------------------------------------------------ fields
    @gui_slot
    def _on_dataset_ready(self, path: str) -> None:
        self.params.set("dataset", path)

    def _dataset_changed(self, *_: Any) -> None:
        """Pick the preset that trains on the store's kind."""
        from napari_reflao.datasets import open_store

        text = self.params.text("dataset")
        try:
            kind = open_store(text).kind if text else None
        except Exception:  # not a store (yet): leave the preset alone
            kind = None
        for preset, k in PRESET_KINDS.items():
            if k == kind and self.params.preset.value != preset:
                self.params.preset.value = preset
                break
        self._default_output()

    def _default_output(self, *_: Any) -> None:
        name = f"{self.params.preset.value}-{self.params.architecture.value}"
        data = self.params.text("dataset")
        base = Path(data).expanduser().parent / "runs" if data else Path.cwd() / "runs"
        self.set_output(base / name)

    def config(self) -> Any:
        """The :class:`~napari_reflao.training.TrainConfig` of the form."""
        from napari_reflao.training import TrainConfig

        form = self.params.values()
        text = form["arch_options"].strip()
        try:
            options = json.loads(text) if text else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"architecture options are not valid JSON: {e}") from None
        if not isinstance(options, dict):
            raise ValueError("architecture options must be a JSON object, e.g. {\"dense\": 512}")
        keep = ("preset", "architecture", "epochs", "batch_size", "lr", "patience", "precision",
                "ema_decay")
        return TrainConfig(arch_options=options, **{k: form[k] for k in keep})

    # ------------------------------------------------------------------ training
    def train(self, *, resume: bool = False) -> None:
        """Train (or resume) on a worker thread."""
        form = self.params.values()
        try:
            config = self.config()
            if form["dataset"] is None or form["out"] is None:
                raise ValueError("choose the dataset store and the run folder first")
        except ValueError as e:
            return show_failure("Training", e)
        data_path, out = form["dataset"], form["out"]

        def body(task: Task) -> Any:
            from napari_reflao.training import StoreSource, train

            if not data_path.exists():
                raise FileNotFoundError(f"no dataset at {data_path}: generate one first")
            data = StoreSource(data_path, seed=config.seed)
            yield from train(config, data, out, resume=resume)

        self.plot.clear()
        set_progress(self.progress, 0, config.epochs)
        set_progress(self.step_progress, 0)
        self.status.setText(
            ("resuming " if resume else "training ") + f"{config.preset} in {wrap_path(out)}"
        )
        self.runner.start(
            f"Training {config.preset}", body, on_progress=self._on_event,
            on_cancelled=lambda: self._cancelled(out),
            on_error=lambda exc: self._failed(f"Training {config.preset}", out, exc),
        )

    def _failed(self, what: str, out: Path, exc: BaseException) -> None:
        """A failure, in the widget's words where the API's would name a keyword.

        The status line says the run failed (not "training …") and both bars go back to
        blank.
        """
        from napari_reflao.training import CheckpointError

        if isinstance(exc, CheckpointError) and "already holds a training run" in str(exc):
            exc = CheckpointError(f"{out} already holds a training run: press Resume to "
                                  "continue it, or choose another run folder")
        show_failure(what, exc)
        self.status.setText(f"<b>not trained</b>: {wrap_path(exc)}")
        reset_progress(self.progress)
        reset_progress(self.step_progress)

    def _cancelled(self, out: Path) -> None:
        from napari_reflao.training import CHECKPOINT_FILE

        self.status.setText(
            f"cancelled; the checkpoint of the last finished epoch is kept in {wrap_path(out)}: "
            "<b>Resume</b> continues from it" if (out / CHECKPOINT_FILE).exists() else
            "cancelled during the first epoch: nothing to resume from")

    def _on_event(self, event: Any) -> None:
        from napari_reflao.training import EpochProgress, StepProgress, TrainingDone

        if isinstance(event, StepProgress):
            set_progress(self.step_progress, event.step, event.steps_per_epoch)
            self.plot.add_step(event.global_step, event.train_loss)
            self.status.setText(
                f"epoch {event.epoch + 1}, step {event.step} / {event.steps_per_epoch}: loss "
                f"{event.train_loss:.4f} rad, {event.samples_per_s:.0f} samples/s"
            )
        elif isinstance(event, EpochProgress):
            set_progress(self.progress, event.epoch + 1, event.epochs)
            self.plot.add_epoch(event.global_step, event.val_mae_rad)
            paths = ", ".join(f"{k} {v:.4f}" for k, v in event.val_mae_by_path.items())
            self.status.setText(
                f"epoch {event.epoch + 1} / {event.epochs}: train {event.train_loss:.4f}, "
                f"val MAE {event.val_mae_rad:.4f} rad ({paths})"
                + (" <b>best</b>" if event.improved else "")
                + ("; early stop" if event.stopped_early else "")
            )
        elif isinstance(event, TrainingDone):
            self._done(event)

    def _done(self, event: Any) -> None:
        self.result = event
        self.progress.value = self.progress.max
        # history from a resumed run starts before this session's curve: draw the epochs
        if not self.plot.val and event.history:
            for h in event.history:
                self.plot.add_epoch(h["global_step"], h["val_mae_rad"])
        best = event.best_val_mae_rad
        if math.isfinite(best):
            self.status.setText(
                f"done: {event.epochs_completed} epochs, best val MAE <b>{best:.4f} rad</b>"
                + ("; stopped early" if event.stopped_early else "")
                + f"<br>model: {wrap_path(event.model_path)}"
            )
            self.rig.last_model = event.model_path
            self.rig.model_ready.emit(event.model_path)
        else:
            self.status.setText(
                f"nothing left to train in {wrap_path(Path(event.checkpoint_path).parent)}"
            )
