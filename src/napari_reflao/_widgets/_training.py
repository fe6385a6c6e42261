"""Training: train a network on a dataset store with a live loss curve; cancel, resume."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qtpy.QtWidgets import (
    QComboBox,
    QLineEdit,
    QProgressBar,
)

from napari_reflao._widgets._base import ResumableWidget
from napari_reflao._widgets._common import (
    float_box,
    form,
    gui_slot,
    int_box,
    path_row,
    status_label,
    wrap_path,
)
from napari_reflao._widgets._plots import LossCanvas
from napari_reflao.network.spec import ARCHITECTURE_NAMES, PRESET_KINDS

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
        self.dataset = QLineEdit(self.rig.last_dataset or "")
        self.dataset.setPlaceholderText("dataset store (a .zarr folder)")
        self.dataset.editingFinished.connect(self._dataset_changed)
        self.preset = QComboBox()
        self.preset.addItems(list(PRESET_KINDS))
        self.preset.setToolTip("network1: independent, network2: coupled (mirror), "
                               "network3: detection only (guide stars)")
        self.architecture = QComboBox()
        self.architecture.addItems(list(ARCHITECTURE_NAMES))
        self.options = QLineEdit()
        self.options.setPlaceholderText('architecture options as JSON, e.g. {"dense": 512}')
        self.epochs = int_box(1, 100_000, 10)
        self.batch = int_box(1, 4096, 64)
        self.lr = float_box(1e-6, 1.0, 1e-4, decimals=6, step=1e-4)
        self.patience = int_box(0, 1000, 5, off="off", tooltip="early stopping after this many "
                                "epochs without improvement (0: off)")
        self.precision = QComboBox()
        self.precision.addItems(["float32", "bfloat16"])
        self.precision.setToolTip(
            "bfloat16: mixed precision, 2-3x faster on CPUs with AVX-512 BF16 / AMX and on "
            "Ampere+ GPUs (slower elsewhere); the saved model is float32 either way"
        )
        self.ema = float_box(0.0, 0.9999, 0.0, decimals=4, step=0.001, off="off",
                             tooltip="moving average of the weights, decay per step (e.g. "
                             "0.999); validation and the saved model use it (0: off)")
        output = self._output_row(str(Path.cwd() / "runs" / "network1-paper"), "Run folder")
        self.preset.currentTextChanged.connect(self._default_output)
        self.architecture.currentTextChanged.connect(self._default_output)

        fields = form(
            ("Dataset", path_row(self.dataset, "Dataset store",
                                 on_chosen=lambda _: self._dataset_changed())),
            ("Preset", self.preset),
            ("Architecture", self.architecture),
            ("Options", self.options),
            ("Epochs", self.epochs),
            ("Batch size", self.batch),
            ("Learning rate", self.lr),
            ("Patience", self.patience),
            ("Precision", self.precision),
            ("Weight average", self.ema),
            ("Run folder", output),
        )
        buttons = self._run_buttons("Train", self.train,
                                    "continue the run in the run folder from its checkpoint")
        self.progress = QProgressBar()
        self.progress.setFormat("epoch %v / %m")
        self.step_progress = QProgressBar()
        self.step_progress.setFormat("step %v / %m")
        self.plot = LossCanvas(self)
        self.status = status_label()
        self.result: Any = None

        lay = self.box
        lay.addLayout(fields)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.step_progress)
        lay.addWidget(self.plot, 1)
        lay.addWidget(self.status)

        self.connect_signal(self.rig.dataset_ready, self._on_dataset_ready)
        if self.dataset.text():
            self._dataset_changed()

    # ------------------------------------------------------------------ fields
    @gui_slot
    def _on_dataset_ready(self, path: str) -> None:
        self.dataset.setText(path)
        self._dataset_changed()

    def _dataset_changed(self) -> None:
        """Pick the preset that trains on the store's kind."""
        from napari_reflao.datasets import open_store

        try:
            kind = open_store(self.dataset.text()).kind
        except Exception:  # not a store (yet): leave the preset alone
            return
        for preset, k in PRESET_KINDS.items():
            if k == kind and self.preset.currentText() != preset:
                self.preset.setCurrentText(preset)
                break
        self._default_output()

    def _default_output(self) -> None:
        if self.output_edited:
            return
        name = f"{self.preset.currentText()}-{self.architecture.currentText()}"
        data = self.dataset.text().strip()
        base = Path(data).parent / "runs" if data else Path.cwd() / "runs"
        self.output.setText(str(base / name))

    def config(self) -> Any:
        """The :class:`~napari_reflao.training.TrainConfig` of the form."""
        from napari_reflao.training import TrainConfig

        text = self.options.text().strip()
        try:
            options = json.loads(text) if text else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"architecture options are not valid JSON: {e}") from None
        if not isinstance(options, dict):
            raise ValueError("architecture options must be a JSON object, e.g. {\"dense\": 512}")
        return TrainConfig(
            preset=self.preset.currentText(), architecture=self.architecture.currentText(),
            arch_options=options, epochs=self.epochs.value(), batch_size=self.batch.value(),
            lr=self.lr.value(), patience=self.patience.value() or None,
            precision=self.precision.currentText(), ema_decay=self.ema.value() or None,
        )

    # ------------------------------------------------------------------ training
    def train(self, *, resume: bool = False) -> None:
        """Train (or resume) on a worker thread."""
        from napari.utils.notifications import show_error

        from napari_reflao._widgets._tasks import describe_error

        try:
            config = self.config()
        except ValueError as e:
            show_error(f"Training: {describe_error(e)}")
            return
        data_path = Path(self.dataset.text().strip()).expanduser()
        out = Path(self.output.text().strip()).expanduser()

        def body(task: Task) -> Any:
            from napari_reflao.training import StoreSource, train

            if not data_path.exists():
                raise FileNotFoundError(f"no dataset at {data_path}: generate one first")
            data = StoreSource(data_path, seed=config.seed)
            yield from train(config, data, out, resume=resume)

        self.plot.clear()
        self.progress.setRange(0, config.epochs)
        self.progress.setValue(0)
        self.step_progress.setValue(0)
        self.status.setText(
            ("resuming " if resume else "training ") + f"{config.preset} in {wrap_path(out)}"
        )
        self.runner.start(
            f"Training {config.preset}", body, on_progress=self._on_event,
            on_cancelled=lambda: self._cancelled(out),
        )

    def _cancelled(self, out: Path) -> None:
        from napari_reflao.training import CHECKPOINT_FILE

        if (out / CHECKPOINT_FILE).exists():
            self.status.setText(
                f"cancelled; the checkpoint of the last finished epoch is kept in "
                f"{wrap_path(out)}: <b>Resume</b> continues from it"
            )
        else:
            self.status.setText("cancelled during the first epoch: nothing to resume from")

    def _on_event(self, event: Any) -> None:
        from napari_reflao.training import EpochProgress, StepProgress, TrainingDone

        if isinstance(event, StepProgress):
            self.step_progress.setRange(0, event.steps_per_epoch)
            self.step_progress.setValue(event.step)
            self.plot.add_step(event.global_step, event.train_loss)
            self.status.setText(
                f"epoch {event.epoch + 1}, step {event.step} / {event.steps_per_epoch}: loss "
                f"{event.train_loss:.4f} rad, {event.samples_per_s:.0f} samples/s"
            )
        elif isinstance(event, EpochProgress):
            self.progress.setRange(0, event.epochs)
            self.progress.setValue(event.epoch + 1)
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
        self.progress.setValue(self.progress.maximum())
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
