"""Dataset: generate a training dataset on the microscope or in simulation; cancel, resume."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from qtpy.QtWidgets import (
    QCheckBox,
    QComboBox,
    QProgressBar,
)

from napari_reflao._widgets._base import ResumableWidget
from napari_reflao._widgets._common import (
    float_box,
    form,
    int_box,
    status_label,
    wrap_path,
)
from napari_reflao.datasets import DATASET_KINDS, DEFAULT_CHUNK_SIZE

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    import numpy as np

    from napari_reflao._widgets._tasks import Task
    from napari_reflao.rig import Rig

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
    """The microscope for ``iter_generate(backend="devices")``, sharing the devices fairly.

    A chunk of samples is acquired under the rig's lock (:meth:`acquire`, the microscope's
    pipelined batch: each sample's display and snap are never split by another widget), and
    the lock is free between chunks, so a live view or an SLM edit is not locked out of a run
    that takes hours. Cancellable between samples; counting snaps for a finer progress bar. The
    microscope's record (and the SLM widget) is updated once per chunk.
    """

    def __init__(self, rig: Rig, task: Task) -> None:
        self._rig = rig
        self._scope = rig.require_microscope()
        self._task = task
        self.snaps = 0
        self.stack_shape = self._scope.stack_shape

    def describe(self) -> dict[str, Any]:
        return self._scope.describe()

    def acquire(self, pairs: Iterable[Any]) -> Iterator[np.ndarray]:
        self._task.check()
        with self._rig.lock:
            stacks = self._scope.acquire(pairs)
            try:
                for stack in stacks:
                    self._count()
                    yield stack
                    self._task.check()
            finally:  # the microscope's generator records what the SLM shows as it closes
                close = getattr(stacks, "close", None)
                if close is not None:
                    close()

    def display(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        self._task.check()
        with self._rig.lock:
            self._scope.display(exc_rad, det_rad)

    def snap_stack(self) -> np.ndarray:
        with self._rig.lock:
            stack = self._scope.snap_stack()
        self._count()
        return stack

    def _count(self) -> None:
        self.snaps += 1
        self._task.report(("snap", self.snaps))


class DatasetWidget(ResumableWidget):
    """Generate (or resume) a dataset store of focus stacks and their SLM coefficients.

    *Microscope* drives the loaded devices (each sample displayed on the SLM, then snapped),
    *direct simulation* renders with the forward model. Every chunk is appended atomically:
    *Cancel* keeps what was written and *Resume* continues it (the recipe, seed and optics
    must match; the store refuses otherwise, naming what differs).
    """

    def _build(self) -> None:
        self.kind = QComboBox()
        for k in DATASET_KINDS:
            self.kind.addItem(k)
            self.kind.setItemData(self.kind.count() - 1, _KIND_HELP.get(k, ""), 3)  # tooltip
        self.count = int_box(1, 10_000_000, 1000)
        self.scale = float_box(0.0, 3.0, 0.25, decimals=3, step=0.05,
                               tooltip="recipe scale: 1 = the paper's recipe (5.98 rad RMS, needs "
                               "a 256-pixel pupil grid); 0.25 is the default")
        self.seed = int_box(0, 2**31 - 1, 0)
        self.modes = int_box(2, 66, self.rig.n_modes, tooltip="Zernike modes per path J (Z1..ZJ)")
        self.chunk = int_box(1, 100_000, DEFAULT_CHUNK_SIZE,
                             tooltip="samples per atomic append (resume granularity)")
        self.backend = QComboBox()
        for key, text in BACKEND_LABELS.items():
            self.backend.addItem(text, key)
        output = self._output_row(str(Path.cwd() / "data" / "independent.zarr"),
                                  "Dataset folder")
        self.kind.currentTextChanged.connect(self._kind_changed)
        self.overwrite = QCheckBox("overwrite an existing store")
        fields = form(
            ("Kind", self.kind),
            ("Samples", self.count),
            ("Recipe scale", self.scale),
            ("Seed", self.seed),
            ("Modes J", self.modes),
            ("Chunk", self.chunk),
            ("Backend", self.backend),
            ("Output", output),
            ("", self.overwrite),
        )

        buttons = self._run_buttons("Generate", self.generate,
                                    "continue the store at the output path")
        self.progress = QProgressBar()
        self.progress.setFormat("%v / %m samples")
        self.status = status_label()
        self.report: Any = None
        self._done = 0

        lay = self.box
        lay.addLayout(fields)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addStretch(1)

    def _kind_changed(self, kind: str) -> None:
        if not self.output_edited:
            self.output.setText(str(Path(self.output.text()).with_name(f"{kind}.zarr")))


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
