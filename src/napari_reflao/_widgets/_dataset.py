"""Dataset: generate a training dataset on the microscope or in simulation; cancel, resume."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from napari_reflao._forms import dataset_params
from napari_reflao._widgets._base import ResumableWidget
from napari_reflao._widgets._common import status_label, wrap_path
from napari_reflao._widgets._form import progress_bar, reset_progress, set_progress
from napari_reflao._widgets._tasks import show_failure
from napari_reflao.rig import LockedAcquisition

if TYPE_CHECKING:
    from napari_reflao._widgets._tasks import Task

__all__ = ["DatasetWidget"]


class DatasetWidget(ResumableWidget):
    """Generate (or resume) a dataset store of focus stacks and their SLM coefficients.

    *Microscope* drives the loaded devices (each sample displayed on the SLM, then snapped),
    *direct simulation* renders with the forward model. Every chunk is appended atomically:
    *Cancel* keeps what was written and *Resume* continues it (the recipe, seed and optics
    must match; the store refuses otherwise, naming what differs).
    """

    output_field = "path"

    def _build(self) -> None:
        self.params = self.form(dataset_params(), "dataset")
        self.add(self.params)
        self._run_buttons("Generate", self.generate, "continue the store at the output path")
        self.progress = progress_bar("%v / %m samples")
        self.status = status_label()
        self.report: Any = None
        self._done = 0
        self.add(self.progress, self.status)
        self.gui.native.layout().addStretch(1)
        self.params.kind.changed.connect(self._default_output)
        if not self.params.text("path"):  # else: the one remembered from the last session
            self._default_output()

    def _default_output(self, *_: Any) -> None:
        kind = self.params.kind.value
        current = self.params.text("path")
        base = Path(current).parent if current else Path.cwd() / "data"
        self.set_output(base / f"{kind}.zarr")

    # ------------------------------------------------------------------ generation
    def generate(self, *, resume: bool = False) -> None:
        """Start (or resume) generation on a worker thread."""
        from napari_reflao.datasets import iter_generate

        form = self.params.values()
        path = form.pop("path")
        if path is None:
            return show_failure("Dataset", ValueError("choose the output store first"))
        backend = form["backend"] or "direct"
        grown = ""
        if resume:
            grown = self._grow_count_to_store(path)
            form["n_samples"] = self.params.n_samples.value
        options: dict[str, Any] = {
            **form, "backend": backend, "resume": resume,
            "overwrite": form["overwrite"] and not resume,
            "chunk_size": None if resume else form["chunk_size"],
        }
        rig = self.rig

        def body(task: Task) -> Any:
            acquisition = None
            previous = (rig.exc_rad, rig.det_rad)
            if backend == "devices":
                acquisition = LockedAcquisition(
                    rig, check=task.check, on_snap=lambda n: task.report(("snap", n)))
                options.update(acquisition=acquisition, config=rig.config_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                report = yield from iter_generate(path, **options)
            finally:
                if acquisition is not None:  # show again what was displayed before
                    rig.display(*previous)
            return report

        set_progress(self.progress, 0, options["n_samples"])
        self._done = 0
        self.status.setText(("resuming " if resume else "generating ") + wrap_path(path) + grown)
        self.runner.start(
            f"Dataset {path.name}", body, on_progress=self._on_progress, on_done=self._finished,
            on_cancelled=lambda: self._cancelled(path), on_error=self._failed,
        )

    def _failed(self, exc: BaseException) -> None:
        """A failure, in the widget's words where the API's would name a keyword.

        The status line says nothing was generated and the bar goes back to blank.
        """
        from napari_reflao.datasets import StoreExistsError

        if isinstance(exc, StoreExistsError) and "already exists" in str(exc):
            path = self.params.values()["path"]
            exc = StoreExistsError(
                f"{path} already exists: tick '{self.params.overwrite.text}' to replace it, or "
                "press Resume to continue it")
        show_failure("Dataset", exc)
        self.status.setText(f"<b>not generated</b>: {wrap_path(exc)}")
        reset_progress(self.progress)  # idle again: blank, not "0 / 4 samples"

    def _grow_count_to_store(self, path: Path) -> str:
        """A store only grows: resuming with fewer samples than it holds means "finish it".

        Returns the status line's note saying so ("" when the count was not raised).
        """
        from napari_reflao.datasets import open_store

        try:
            target = open_store(path).n_target
        except Exception:  # no store there: resume starts a new one
            return ""
        asked = self.params.n_samples.value
        if asked >= target:
            return ""
        self.params.n_samples.value = target
        return (f" (Samples raised from {asked} to the {target} the store was started with: a "
                "store does not shrink; Cancel stops it early and keeps what is done)")

    def _on_progress(self, item: Any) -> None:
        if item and item[0] == "snap":
            set_progress(self.progress, self._done + 1)
            return
        done, total = item
        self._done = int(done)
        set_progress(self.progress, done, total)

    def _finished(self, report: Any) -> None:
        self.report = report
        set_progress(self.progress, report.n_completed, report.n_samples)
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
        except Exception:  # nothing was written (the store is removed then)
            return self.status.setText(f"cancelled before the first chunk; nothing kept at "
                                       f"{wrap_path(path)}")
        set_progress(self.progress, kept)
        self.status.setText(f"cancelled: {kept} samples kept in {wrap_path(path)}; "
                            "<b>Resume</b> continues")
