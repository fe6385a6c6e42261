"""Dataset: generate a training dataset on the microscope or in simulation; cancel, resume."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from qtpy.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QWidget,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import status_label, wrap_path
from napari_reflao.datasets import DATASET_KINDS, DEFAULT_CHUNK_SIZE

if TYPE_CHECKING:
    import napari
    import numpy as np

    from napari_reflao._widgets._rig import Rig
    from napari_reflao._widgets._tasks import Task

__all__ = ["DatasetWidget"]

BACKEND_LABELS = {
    "devices": "microscope (loaded config)",
    "direct": "direct simulation (forward model)",
}
_KIND_HELP = {
    "independent": "excitation and detection drawn independently (Network 1)",
    "coupled": "detection = excitation ± 30 % (Network 2, mirror)",
    "detection": "detection only (Network 3, guide stars)",
}


class _LockedAcquisition:
    """The microscope for ``iter_generate(backend="devices")``.

    Under the rig's lock; quiet (the rig's SLM state is restored at the end rather than updated
    per sample); cancellable between samples; counting snaps for a finer progress bar.
    """

    def __init__(self, rig: Rig, task: Task) -> None:
        self._rig = rig
        self._scope = rig.require_microscope()
        self._task = task
        self.snaps = 0
        self.stack_shape = self._scope.stack_shape

    def describe(self) -> dict[str, Any]:
        return self._scope.describe()

    def display(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        self._task.check()
        with self._rig.lock:
            self._scope.display(exc_rad, det_rad)

    def snap_stack(self) -> np.ndarray:
        with self._rig.lock:
            stack = self._scope.snap_stack()
        self.snaps += 1
        self._task.report(("snap", self.snaps))
        return stack


class DatasetWidget(ReflaoWidget):
    """Generate (or resume) a dataset store of focus stacks and their SLM coefficients.

    *Microscope* drives the loaded devices (each sample displayed on the SLM, then snapped),
    *direct simulation* renders with the forward model. Every chunk is appended atomically:
    *Cancel* keeps what was written and *Resume* continues it (the recipe, seed and optics
    must match; the store refuses otherwise, naming what differs).
    """

    def __init__(
        self,
        napari_viewer: napari.viewer.Viewer | None = None,
        *,
        mmcore: Any = None,
        parent: QWidget | None = None,
    ) -> None:
        super().__init__(napari_viewer, mmcore=mmcore, parent=parent)
        self.kind = QComboBox()
        for k in DATASET_KINDS:
            self.kind.addItem(k)
            self.kind.setItemData(self.kind.count() - 1, _KIND_HELP.get(k, ""), 3)  # tooltip
        self.count = QSpinBox()
        self.count.setRange(1, 10_000_000)
        self.count.setValue(1000)
        self.scale = QDoubleSpinBox()
        self.scale.setRange(0.0, 3.0)
        self.scale.setDecimals(3)
        self.scale.setSingleStep(0.05)
        self.scale.setValue(0.25)
        self.scale.setToolTip("recipe scale: 1 = the paper's recipe (5.98 rad RMS, needs a "
                              "256-pixel pupil grid); 0.25 is the default")
        self.seed = QSpinBox()
        self.seed.setRange(0, 2**31 - 1)
        self.modes = QSpinBox()
        self.modes.setRange(2, 66)
        self.modes.setValue(self.rig.n_modes)
        self.modes.setToolTip("Zernike modes per path J (Z1..ZJ)")
        self.chunk = QSpinBox()
        self.chunk.setRange(1, 100_000)
        self.chunk.setValue(DEFAULT_CHUNK_SIZE)
        self.chunk.setToolTip("samples per atomic append (resume granularity)")
        self.backend = QComboBox()
        for key, text in BACKEND_LABELS.items():
            self.backend.addItem(text, key)
        self.output = QLineEdit(str(Path.cwd() / "data" / "independent.zarr"))
        self._output_edited = False
        self.output.textEdited.connect(lambda _: setattr(self, "_output_edited", True))
        self.kind.currentTextChanged.connect(self._kind_changed)
        browse = QPushButton("…")
        browse.clicked.connect(self._browse)
        out_row = QHBoxLayout()
        out_row.addWidget(self.output, 1)
        out_row.addWidget(browse)
        self.overwrite = QCheckBox("overwrite an existing store")

        form = QFormLayout()
        form.addRow("Kind", self.kind)
        form.addRow("Samples", self.count)
        form.addRow("Recipe scale", self.scale)
        form.addRow("Seed", self.seed)
        form.addRow("Modes J", self.modes)
        form.addRow("Chunk", self.chunk)
        form.addRow("Backend", self.backend)
        form.addRow("Output", out_row)
        form.addRow("", self.overwrite)

        self.generate_button = QPushButton("Generate")
        self.generate_button.clicked.connect(lambda: self.generate(resume=False))
        self.resume_button = QPushButton("Resume")
        self.resume_button.setToolTip("continue the store at the output path")
        self.resume_button.clicked.connect(lambda: self.generate(resume=True))
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.runner.cancel)
        buttons = QHBoxLayout()
        for b in (self.generate_button, self.resume_button, self.cancel_button):
            buttons.addWidget(b)
        self.progress = QProgressBar()
        self.progress.setFormat("%v / %m samples")
        self.status = status_label()
        self.report: Any = None
        self._done = 0

        lay = self.box
        lay.addLayout(form)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addStretch(1)

    def _kind_changed(self, kind: str) -> None:
        if not self._output_edited:
            self.output.setText(str(Path(self.output.text()).with_name(f"{kind}.zarr")))

    def _browse(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Dataset folder", self.output.text())
        if path:
            self.output.setText(path)
            self._output_edited = True

    def _on_busy(self, busy: bool) -> None:
        self.generate_button.setEnabled(not busy)
        self.resume_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)

    # ------------------------------------------------------------------ generation
    def generate(self, *, resume: bool = False) -> None:
        """Start (or resume) generation on a worker thread."""
        from napari_reflao.datasets import iter_generate

        path = Path(self.output.text()).expanduser()
        backend = self.backend.currentData()
        if resume:
            self._grow_count_to_store(path)
        options: dict[str, Any] = {
            "kind": self.kind.currentText(), "n_samples": self.count.value(),
            "scale": self.scale.value(), "seed": self.seed.value(),
            "n_modes": self.modes.value(), "backend": backend,
            "resume": resume, "overwrite": self.overwrite.isChecked() and not resume,
            "chunk_size": None if resume else self.chunk.value(),
        }
        rig = self.rig

        def body(task: Task) -> Any:
            acquisition = None
            previous = (rig.exc_rad, rig.det_rad)
            if backend == "devices":
                acquisition = _LockedAcquisition(rig, task)
                options.update(acquisition=acquisition, config=rig.config_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                report = yield from iter_generate(path, **options)
            finally:
                if acquisition is not None:  # show again what was displayed before
                    rig.display(*previous)
            return report

        self.progress.setRange(0, self.count.value())
        self.progress.setValue(0)
        self._done = 0
        self.status.setText(("resuming " if resume else "generating ") + wrap_path(path))
        self.runner.start(
            f"Dataset {path.name}", body, on_progress=self._on_progress, on_done=self._finished,
            on_cancelled=lambda: self._cancelled(path),
        )

    def _grow_count_to_store(self, path: Path) -> None:
        """A store only grows: resuming with fewer samples than it holds means "finish it"."""
        from napari_reflao.datasets import open_store

        try:
            target = open_store(path).n_target
        except Exception:  # no store there: resume starts a new one
            return
        if self.count.value() < target:
            self.count.setValue(target)

    def _on_progress(self, item: Any) -> None:
        if item and item[0] == "snap":
            self.progress.setValue(min(self.progress.maximum(), self._done + 1))
            return
        done, total = item
        self._done = int(done)
        self.progress.setRange(0, int(total))
        self.progress.setValue(int(done))

    def _finished(self, report: Any) -> None:
        self.report = report
        self.progress.setRange(0, report.n_samples)
        self.progress.setValue(report.n_completed)
        self.status.setText(
            f"<b>{wrap_path(report.path)}</b>: {report.n_completed} / {report.n_samples} samples "
            f"({report.kind}, {report.backend}); {report.n_generated} generated in "
            f"{report.elapsed_s:.1f} s ({report.samples_per_s:.1f} samples/s)"
        )
        self.rig.last_dataset = str(report.path)
        self.rig.dataset_ready.emit(str(report.path))

    def _cancelled(self, path: Path) -> None:
        from napari_reflao.datasets import open_store

        try:
            kept = len(open_store(path))
            self.progress.setValue(kept)
            self.status.setText(
                f"cancelled: {kept} samples kept in {wrap_path(path)}; <b>Resume</b> continues"
            )
        except Exception:  # nothing was written (the store is removed then)
            self.status.setText(
                f"cancelled before the first chunk; nothing kept at {wrap_path(path)}"
            )
