"""Correction: predict the aberrations from a focus stack, apply / revert, close the loop."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from qtpy.QtWidgets import (
    QCheckBox,
    QComboBox,
    QGridLayout,
    QHeaderView,
    QLineEdit,
    QTableWidget,
    QTableWidgetItem,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    button,
    float_box,
    form,
    gui_slot,
    header,
    int_box,
    path_row,
    place,
    show_image,
    status_label,
    wrap_path,
)
from napari_reflao._widgets._focus_stack import show_stack
from napari_reflao._widgets._plots import BarCanvas
from napari_reflao._widgets._slm import show_phase_pair

if TYPE_CHECKING:
    from napari_reflao._widgets._tasks import Task
    from napari_reflao.correction import Corrector
    from napari_reflao.truth import BenchTruth, FocusTruth

__all__ = ["CorrectionWidget"]


def _modes(modes: Any) -> str:
    return " ".join(f"Z{j}" for j in modes) or "none"

DEFAULT_MODEL = "network2"
MODES = {"mirror": "mirror (network 1 / 2)", "guide_star": "guide star (network 3)"}
METHODS = {
    "auto": "best for this rig (mirror + two-photon detector: hybrid)",
    "hybrid": "hybrid: network + two-photon search of the odd modes",
    "network": "network alone (mirror: the even modes)",
}
METRIC_ROWS = ("excitation Strehl", "two-photon signal", "predicted RMS (rad)", "camera frames",
               "two-photon frames", "rig time (s)")
PREDICTION_LAYERS = ("prediction: excitation phase", "prediction: detection phase")
FOCUS_LAYERS = ("excitation focus: before", "excitation focus: after")
_FOCUS_CROP_PX = 32  # of the full-period focal grid (pitch lambda / 4 NA): 8 lambda / NA wide
_FOCUS_ZOOM = 4  # shown 128 px wide


class CorrectionWidget(ReflaoWidget):
    """Estimate aberrations with a trained network and correct the excitation focus.

    *Predict* snaps a stack and shows the predicted excitation and detection phase (layers
    and a bar chart); *Apply* displays the negated excitation prediction on top of what the SLM
    shows (and the detection one with *correct detection too*); *Revert* goes back one step;
    *Closed loop* repeats until the predicted residual stops falling
    (``napari_reflao.correction.Corrector``, on the rig's microscope: what the SLM shows is
    the microscope's record, so a pattern set in the SLM widget is what the next correction
    adds to). Each action holds the rig's lock for its whole length. On the simulated bench the
    excitation focus before and after, its Strehl ratio and two-photon signal come from the
    ground truth (``napari_reflao.truth.BenchTruth``).

    *Correct* runs the method chosen under *Method* from what the SLM shows: by default the best
    on the benchmark for the hardware present (docs/benchmarks.md): in mirror mode with a
    two-photon detector the hybrid correction (``napari_reflao.correction.hybrid_correct``: the
    network for the even modes, two-photon frames for the odd ones a mirror hides), else the
    network alone, which in mirror mode leaves the odd modes as they are (and says so). The
    table counts every frame the last action took, and the time a rig needs for them.
    """

    def _build(self) -> None:
        self.model = QLineEdit(self.rig.last_model or DEFAULT_MODEL)
        self.model.setToolTip("a model folder, or a shipped model name (network2, network3)")
        self.mode = QComboBox()
        for key, text in MODES.items():
            self.mode.addItem(text, key)
        self.mapping = QComboBox()
        self.mapping.addItem("point guide star (identity)", "point")
        self.mapping.addItem("correspondence matrix (Calibration)", "matrix")
        self.method = QComboBox()
        for key, text in METHODS.items():
            self.method.addItem(text, key)
        self.method.setToolTip(
            "what Correct runs; auto: the hybrid in mirror mode when the config has a two-photon "
            "detector, else the network alone"
        )
        self.gain = float_box(0.05, 1.5, 1.0, step=0.1)
        self.iterations = int_box(1, 100, 5)
        self.detection = QCheckBox("correct detection too")
        self.detection.setToolTip(
            "Apply: also correct the detection half. The closed loop always corrects it in "
            "mirror mode with a network that predicts it (network 1 / 2), so that each stack "
            "stays like the ones the network was trained on."
        )
        fields = form(
            ("Model", path_row(self.model, "Model folder")),
            ("Mode", self.mode),
            ("Guide-star mapping", self.mapping),
            ("Method", self.method),
            ("Gain", self.gain),
            ("Loop iterations", self.iterations),
            ("", self.detection),
        )

        self.predict_button = button("Predict", self.predict)
        self.apply_button = button("Apply", self.apply)
        self.revert_button = button("Revert", self.revert)
        self.loop_button = button("Closed loop", self.closed_loop)
        self.correct_button = button("Correct", self.correct)
        self.cancel_button = button("Cancel", self.runner.cancel)
        grid = QGridLayout()
        for k, b in enumerate((self.predict_button, self.apply_button, self.revert_button)):
            grid.addWidget(b, 0, k)
        grid.addWidget(self.correct_button, 1, 0)
        grid.addWidget(self.loop_button, 1, 1)
        grid.addWidget(self.cancel_button, 1, 2)

        self.bars = BarCanvas(self, "predicted aberration")
        self.metrics = QTableWidget(len(METRIC_ROWS), 2)
        self.metrics.setHorizontalHeaderLabels(["before", "after"])
        self.metrics.setVerticalHeaderLabels(list(METRIC_ROWS))
        header(self.metrics).setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.metrics.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.metrics.setFixedHeight(214)
        self.status = status_label()

        lay = self.box
        lay.addLayout(fields)
        lay.addLayout(grid)
        lay.addWidget(self.bars, 1)
        lay.addWidget(self.metrics)
        lay.addWidget(self.status)

        self.estimate: Any = None
        self.loop_result: Any = None
        self.correction_result: Any = None
        self.before: FocusTruth | None = None
        self.after: FocusTruth | None = None
        self._corrector: Corrector | None = None
        self._corrector_key: tuple[Any, ...] | None = None
        self._truth: BenchTruth | None = None
        self.mode.currentIndexChanged.connect(self._mode_changed)
        self.connect_signal(self.rig.model_ready, self._on_model_ready)
        self.connect_signal(self.rig.microscope_changed, self._on_microscope)
        self._mode_changed()
        self._on_busy(False)

    # ------------------------------------------------------------------ fields
    def _mode_changed(self) -> None:
        self.mapping.setEnabled(self.mode.currentData() == "guide_star")

    @gui_slot
    def _on_model_ready(self, path: str) -> None:
        self.model.setText(path)
        self.status.setText(f"model: the newly trained {wrap_path(path)}")

    @gui_slot
    def _on_microscope(self) -> None:
        self._corrector = self._corrector_key = None  # a new core state: forget the undo steps
        self._on_busy(self.runner.is_busy)

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        for b in (self.predict_button, self.loop_button, self.correct_button):
            b.setEnabled(ok and not busy)
        self.apply_button.setEnabled(ok and not busy and self.estimate is not None)
        self.revert_button.setEnabled(ok and not busy and self._corrector is not None)
        self.cancel_button.setEnabled(busy)

    # ------------------------------------------------------------------ corrector
    def _corrector_for(self, form: dict[str, Any]) -> Corrector:
        """The Corrector for the form's model and mode on the rig's microscope.

        Loaded on first use and kept (with its undo steps) while the model file, the mode and
        the microscope stay the same; runs on the worker thread.
        """
        from napari_reflao.correction import Corrector
        from napari_reflao.network import resolve_model_path

        rig = self.rig
        scope = rig.require_microscope()
        path = Path(resolve_model_path(form["model"]))
        mode, mapping = form["mode"], form["mapping"]
        matrix = rig.correspondence if mode == "guide_star" and mapping == "matrix" else None
        if mode == "guide_star" and mapping == "matrix" and matrix is None:
            raise ValueError(
                "guide-star mode with the correspondence matrix needs a calibration: measure "
                "it in the Calibration widget first (or choose the point mapping)"
            )
        files = list(path.glob("*")) if path.is_dir() else [path] if path.exists() else []
        stamp = max((f.stat().st_mtime_ns for f in files), default=0)  # retrained: reload
        key = (id(scope), str(path.resolve()), stamp, mode, mapping, id(matrix))
        if self._corrector is None or self._corrector_key != key:
            self._corrector = Corrector.from_model(
                scope, str(path), mode=mode, mapping=mapping, matrix=matrix
            )
            self._corrector_key = key
        return self._corrector

    def _focus(self, exc_rad: np.ndarray) -> FocusTruth | None:
        """The true excitation focus with ``exc_rad`` shown (``None`` on a real rig)."""
        from napari_reflao.truth import BenchTruth

        bench = self.rig.bench
        if bench is None:
            return None
        if self._truth is None or self._truth.bench is not bench:
            self._truth = BenchTruth(bench, self.rig.n_modes)
        return self._truth(exc_rad, focus_px=_FOCUS_CROP_PX)

    def _snapshot_form(self) -> dict[str, Any]:
        """The form's values, read on the GUI thread for a worker to use."""
        return {
            "model": self.model.text().strip() or DEFAULT_MODEL,
            "mode": self.mode.currentData(), "mapping": self.mapping.currentData(),
            "gain": self.gain.value(), "iterations": self.iterations.value(),
            "detection": self.detection.isChecked(), "method": self.method.currentData(),
        }

    def _counted(self, scope: Any, start: Any) -> tuple[Any, float]:
        """Frames since ``start`` (the microscope's counts) and their time on a rig (s)."""
        used = scope.counts - start
        return used, scope.rig_time_s(used)

    # ------------------------------------------------------------------ actions
    def predict(self) -> None:
        """Snap a stack and predict the aberrations (worker thread)."""
        form, rig = self._snapshot_form(), self.rig

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)
            scope = rig.require_microscope()
            with rig.lock:
                start = scope.counts
                stack, shown = corr.acquire(), rig.exc_rad
                frames = self._counted(scope, start)
            return corr.estimate(stack), stack[0], self._focus(shown), frames

        self.status.setText("predicting …")
        self.runner.start("Prediction", body, on_done=self._predicted)

    def _predicted(self, result: tuple[Any, np.ndarray, FocusTruth | None, Any]) -> None:
        estimate, stack, before, frames = result
        self._set_frames(*frames)
        self.estimate, self.before, self.after = estimate, before, None
        show_stack(self.viewer, stack)
        det = estimate.det_rad
        show_phase_pair(self.viewer, PREDICTION_LAYERS, estimate.exc_rad, det, "prediction")
        self.bars.show_coefficients(
            {"excitation": estimate.exc_rad, "detection": det},
            title="predicted aberration (SLM pattern included)",
        )
        rms = float(np.sqrt(np.sum(np.asarray(estimate.exc_rad)[1:] ** 2)))
        self._set_metrics(0, before, rms)
        self._set_metrics(1, None, None)
        if before is not None:
            self._show_focus()
        self.status.setText(
            f"predicted: excitation RMS {rms:.3f} rad"
            + ("" if det is None else f", detection RMS {np.sqrt(np.sum(det[1:] ** 2)):.3f} rad")
            + ". <b>Apply</b> displays the correction."
        )
        self._on_busy(False)

    def apply(self) -> None:
        """Display the negated prediction on top of what the SLM shows (worker thread)."""
        if self.estimate is None:
            from napari.utils.notifications import show_error

            show_error("Apply: predict first")
            return
        estimate, rig, form = self.estimate, self.rig, self._snapshot_form()

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)
            with rig.lock:
                shown = corr.apply(estimate, detection=form["detection"], gain=form["gain"])
            return self._focus(shown)

        self.runner.start("Applying the correction", body,
                          on_done=lambda m: self._now(m, "correction applied"))

    def revert(self) -> None:
        """Display the state before the last apply (worker thread)."""
        corr, rig = self._corrector, self.rig
        if corr is None:
            return

        def body(task: Task) -> Any:
            with rig.lock:
                corr.revert()
                shown = rig.exc_rad
            return self._focus(shown)

        self.runner.start("Reverting the correction", body,
                          on_done=lambda m: self._now(m, "reverted to the previous SLM state"))

    def closed_loop(self) -> None:
        """Predict and correct until the predicted residual stops falling (worker thread)."""
        rig, form = self.rig, self._snapshot_form()

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)

            def progress(done: int, total: int) -> None:
                task.report(("update", self._focus(rig.exc_rad)))
                task.check()

            scope = rig.require_microscope()
            with rig.lock:
                start = scope.counts
                task.report(("start", self._focus(rig.exc_rad)))
                result = corr.closed_loop(
                    form["iterations"], gain=form["gain"],
                    detection=True if form["detection"] else None,  # None: the network's default
                    progress=progress,
                )
                frames = self._counted(scope, start)
            return result, self._focus(result.correction_rad), frames

        self.status.setText("closed loop …")
        self.runner.start("Closed-loop correction", body, on_progress=self._loop_step,
                          on_done=self._loop_done)

    def _loop_step(self, item: tuple[str, FocusTruth | None]) -> None:
        what, metrics = item
        if what == "start":
            self.before, self.after = metrics, None
            self._set_metrics(0, metrics, None)
            if metrics is not None:
                self._show_focus()
        else:
            self._now(metrics, "closed loop: correction updated")

    def _loop_done(self, result: tuple[Any, FocusTruth | None, Any]) -> None:
        loop, metrics, frames = result
        self.loop_result = loop
        self._set_frames(*frames)
        self._now(metrics, "")
        res = ", ".join(f"{r:.3f}" for r in loop.residual_rms_rad)
        self.bars.show_coefficients({"excitation correction": loop.correction_rad},
                                    title="excitation correction displayed")
        self.status.setText(
            f"closed loop: {loop.iterations} updates from {loop.stacks_used} stacks in "
            f"{loop.elapsed_s:.1f} s; predicted residual RMS per iteration: {res} rad"
        )

    def correct(self) -> None:
        """Run the chosen method (*Method*) from what the SLM shows (worker thread)."""
        rig, form = self.rig, self._snapshot_form()

        def body(task: Task) -> Any:
            from napari_reflao.correction import (
                TwoPhotonSignal,
                apply_visible,
                hybrid_correct,
            )

            corr = self._corrector_for(form)
            scope = rig.require_microscope()
            method = form["method"]
            if method == "auto":
                method = ("hybrid" if scope.two_photon is not None and form["mode"] == "mirror"
                          else "network")
            if method == "hybrid" and scope.two_photon is None:
                raise ValueError("the hybrid correction needs a two-photon detector in the config "
                                 "(a camera labelled 'TwoPhoton', docs/hardware.md)")
            if method == "hybrid" and form["mode"] != "mirror":
                raise ValueError("the hybrid correction is for mirror mode: a guide star shows "
                                 "every mode to the network (choose the network alone)")
            with rig.lock:
                start = scope.counts
                task.report(("start", self._focus(rig.exc_rad)))
                if method == "hybrid":
                    result = hybrid_correct(corr, TwoPhotonSignal(scope))
                    note = ("hybrid: the network for " + _modes(result.network_modes)
                            + "; two-photon search of " + _modes(result.search_modes))
                else:
                    est = corr.estimate(corr.acquire())
                    if form["mode"] == "mirror":
                        _, left = apply_visible(corr, est, detection=form["detection"])
                        note = ("network alone; left alone (a reflected stack cannot see them): "
                                + _modes(left))
                    else:
                        corr.apply(est, detection=form["detection"])
                        note = "network alone"
                    result = est
                frames = self._counted(scope, start)
            return result, self._focus(rig.exc_rad), frames, note

        self.status.setText("correcting …")
        self.runner.start("Correction", body, on_progress=self._loop_step,
                          on_done=self._corrected)

    def _corrected(self, result: tuple[Any, FocusTruth | None, Any, str]) -> None:
        res, metrics, frames, note = result
        self.correction_result = res
        self._set_frames(*frames)
        used, rig_s = frames
        self._now(metrics, note)
        self.status.setText(
            self.status.text() + f" ({used.camera_frames} camera + {used.two_photon_frames} "
            f"two-photon frames, {rig_s:.1f} s on a rig)"
        )

    # ------------------------------------------------------------------ display
    def _set_frames(self, used: Any, rig_s: float) -> None:
        """The last action's frames (camera, two-photon) and its rig time, in the table."""
        for row, text in ((3, str(used.camera_frames)), (4, str(used.two_photon_frames)),
                          (5, f"{rig_s:.2f}")):
            self.metrics.setItem(row, 1, QTableWidgetItem(text))
            self.metrics.setItem(row, 0, QTableWidgetItem(""))

    def _now(self, metrics: FocusTruth | None, message: str) -> None:
        self.after = metrics
        self._set_metrics(1, metrics, None)
        if metrics is not None:
            self._show_focus()
        if message:
            if metrics is not None and self.before is not None:
                message += (
                    f": two-photon signal {self.before.two_photon:.3f} → "
                    f"{metrics.two_photon:.3f}, Strehl {self.before.strehl:.3f} → "
                    f"{metrics.strehl:.3f}"
                )
            self.status.setText(message)
        self._on_busy(False)

    def _set_metrics(self, column: int, m: FocusTruth | None, rms: float | None) -> None:
        values = [
            "n/a" if m is None else f"{m.strehl:.3f}",
            "n/a" if m is None else f"{m.two_photon:.3f}",
            "" if rms is None else f"{rms:.3f}",
        ]
        for row, text in enumerate(values):
            self.metrics.setItem(row, column, QTableWidgetItem(text))

    def _show_focus(self) -> None:
        """Excitation focus layers (before / after) on one intensity scale."""
        pair = (self.before, self.after)
        shown = [x.focus for x in pair if x is not None and x.focus is not None]
        top = max(max(float(f.max()) for f in shown), 1e-6) if shown else 1.0
        for k, x in enumerate(pair):
            if x is None or x.focus is None:
                continue
            show_image(
                self.viewer, FOCUS_LAYERS[k], x.focus, colormap="magma",
                contrast_limits=(0.0, top), scale=(_FOCUS_ZOOM, _FOCUS_ZOOM),
                translate=place("focus", 0, k * (_FOCUS_ZOOM * _FOCUS_CROP_PX + 8)),
            )
