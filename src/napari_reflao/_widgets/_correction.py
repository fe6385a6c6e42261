"""Correction: predict the aberrations from a focus stack, apply / revert, close the loop."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import ComboBox
from qtpy.QtWidgets import QSizePolicy, QTableWidgetItem

from napari_reflao._forms import Param, correction_params
from napari_reflao._util import noll_ranges
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    connect_core,
    gui_slot,
    place,
    show_image,
    status_label,
    table,
    wrap_path,
)
from napari_reflao._widgets._focus_stack import (
    focus_stack_of,
    is_focus_stack,
    show_stack,
    show_stack_steps,
)
from napari_reflao._widgets._form import progress_bar, set_progress
from napari_reflao._widgets._models import MODE_NAMES, ModelChooser, model_preset, preset_mode
from napari_reflao._widgets._notes import (
    modes_text,
    plausibility_note,
    profile_beside_config,
    uncertain_note,
)
from napari_reflao._widgets._plots import BarCanvas
from napari_reflao._widgets._slm import COEFFICIENT_FILTER, show_phase_pair
from napari_reflao._widgets._tasks import show_failure
from napari_reflao.optics import rms_wavefront
from napari_reflao.slm import read_coefficients, save_coefficients

if TYPE_CHECKING:
    from collections.abc import Iterator

    from napari_reflao._widgets._tasks import Task
    from napari_reflao.correction import Corrector, Estimate, HybridResult
    from napari_reflao.truth import BenchTruth, FocusTruth

__all__ = ["SNAP", "CorrectionWidget"]

logger = logging.getLogger(__name__)


SNAP = "snap"
"""The stack source that snaps a fresh stack (the other sources are image layers)."""
PREDICTION_FILE = Param(
    "file", Path, "", label="File", widget={"mode": "w", "filter": COEFFICIENT_FILTER},
    help="Save: the prediction as .json (with its uncertainty), or its correction (the negated "
         "prediction, an SLM pattern) as .npy. Load: a prediction, or an SLM pattern (an SLM "
         "widget file, any .npy: a correction, whose negation is loaded)")
METRIC_ROWS = ("Strehl (exc.)", "two-photon signal", "predicted RMS (rad)", "camera frames",
               "two-photon frames", "rig time (s)")
PREDICTION_LAYERS = ("prediction: excitation phase", "prediction: detection phase")
FOCUS_LAYERS = ("excitation focus: before", "excitation focus: after")
TWO_PHOTON_LAYERS = ("two-photon: before", "two-photon: after")
"""The two-photon detector's frames before and after *Correct* (a rig with a detector)."""
TWO_PHOTON_WIDTH_PX = 128
_FOCUS_CROP_PX = 32  # of the full-period focal grid (pitch lambda / 4 NA): 8 lambda / NA wide
_FOCUS_ZOOM = 4  # shown 128 px wide
_LAYER_GAP_PX = 8


_preloading: list[threading.Thread] = []


def preload() -> threading.Thread:
    """Import the network stack (torch) and napari's unit registry on a thread of their own.

    Once per process, when the Correction widget is built, so that the first *Predict* finds
    them loaded. Loading torch's compiled libraries holds the GIL (0.2-0.7 s of stalled event
    loop measured on 2 busy cores): better while the widget docks than after a click.
    """
    if not _preloading:
        def run() -> None:
            try:
                from napari.utils._units import get_unit_registry

                import napari_reflao.correction
                import napari_reflao.network
                import napari_reflao.truth  # noqa: F401

                get_unit_registry()
            except Exception as e:  # pragma: no cover - the first Predict says it again
                logger.debug("preloading the network stack failed: %s", e)

        _preloading.append(threading.Thread(target=run, name="napari-reflao preload",
                                            daemon=True))
        _preloading[0].start()
    return _preloading[0]


class CorrectionWidget(ReflaoWidget):
    """Estimate aberrations with a trained network and correct the excitation focus.

    *Predict* estimates both paths' phase (layers, bars, error bars from a network that gives
    its uncertainty) from a fresh stack or an image layer holding a ``(3, M, M)`` focus stack
    (*Stack*); *Apply* displays the negated prediction on top of what the SLM shows; *Revert*
    goes back one step; *Closed loop* repeats until the predicted residual stops falling
    (``napari_reflao.correction.Corrector`` on the rig's microscope, whose record of the SLM
    it adds to); *Correct* runs *Method* (``auto``: the best on the benchmark for the hardware,
    ``napari_reflao.demo.choose_method``). Each action holds the rig's lock throughout. On the
    simulated bench the true focus before and after (Strehl, two-photon signal) come from
    ``napari_reflao.truth.BenchTruth``; the table counts every frame of the last action and
    its time on a rig. *Save* / *Load* write and read the prediction.
    """

    def _build(self) -> None:
        self.params = self.form([*correction_params(), PREDICTION_FILE], "correction")
        if self.rig.last_model:  # trained in this session: newer than the remembered one
            self.params.model.value = self.rig.last_model
        self.source = ComboBox(choices=self._sources, label="Stack", gui_only=True,
                               tooltip="a fresh snap, or an image layer holding a (3, M, M) "
                                       "focus stack (taken as acquired through a flat SLM)")
        """The layer picker: where Predict takes its stack (not remembered: layers come and
        go)."""
        self.params.insert(0, self.source)
        self.model_choice = ModelChooser(self.params.model, self, self._say,
                                         lambda: self.params.mode.value)
        """The model: a shipped one, or a folder (*Other folder…*); writes ``params.model``."""
        self.params.insert(self.params.index(self.params.model), self.model_choice)
        self.params.model.visible = False  # the value; the combo shows and sets it
        self.add(self.params)
        self.predict_button, self.apply_button, self.revert_button = self.buttons(
            ("Predict", self.predict), ("Apply", self.apply), ("Revert", self.revert))
        self.correct_button, self.loop_button, self.cancel_button = self.buttons(
            ("Correct", self.correct), ("Closed loop", self.closed_loop),
            ("Cancel", self.runner.cancel))
        self.revert_button.tooltip = "nothing to undo"
        self.save_button, self.load_button, _ = self.file_buttons(
            self.params, "the prediction", self.save, self.load)
        self.progress = progress_bar()
        """Progress of Correct (frames taken) and Closed loop (updates)."""
        self.add(self.progress)

        self.bars = BarCanvas(self, "predicted aberration")
        self.bars.setMinimumWidth(0)
        self.metrics = table(["before", "after"], list(METRIC_ROWS))
        self.metrics.verticalHeader().setDefaultSectionSize(22)  # compact: the dock is narrow
        self.metrics.setFixedHeight(22 * len(METRIC_ROWS) + 28)
        self.metrics.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Fixed)
        self.status = status_label()
        self.add(self.bars, stretch=1)
        self.add(self.metrics, self.status)

        self.estimate: Any = None
        self.loop_result: Any = None
        self.correction_result: Any = None
        self.before: FocusTruth | None = None
        self.after: FocusTruth | None = None
        self._cache: dict[bool, tuple[Corrector, Any]] = {}  # still? -> (Corrector, its key)
        self._mismatch = ""  # the model was trained for the other mode (a warning)
        self._spec: tuple[Any, str] = (None, "")  # the last model's spec and name
        self._truth: BenchTruth | None = None
        # what a stack from a layer went through, as far as anyone knows: a flat SLM
        self._still = SimpleNamespace(exc_rad=np.zeros(1), det_rad=np.zeros(1))
        self.params.mode.changed.connect(self._mode_changed)
        self.source.changed.connect(lambda *_: self._on_busy(self.runner.is_busy))
        self.connect_signal(self.rig.model_ready, self._on_model_ready)
        self.connect_signal(self.rig.microscope_changed, self._on_microscope)
        self.connect_signal(self.rig.history_changed, self._on_history)
        if self.viewer is not None:  # the layer choices follow the layer list
            events = self.viewer.layers.events
            for signal in (events.inserted, events.removed, events.moved, events.changed):
                connect_core(self, signal, self._layers_changed)
        self._mode_changed()
        self._on_busy(False)
        preload()  # last: the form's own imports (the correction API) are done by now

    # ------------------------------------------------------------------ fields
    def _say(self, text: str) -> None:
        if hasattr(self, "status"):
            self.status.setText(text)

    def _sources(self, _widget: Any = None) -> list[tuple[str, Any]]:
        layers = [] if self.viewer is None else [
            (f"layer: {layer.name}", layer) for layer in self.viewer.layers
            if is_focus_stack(layer)]
        return [("fresh snap", SNAP), *layers]

    def _layers_changed(self, event: Any = None) -> None:
        self.source.reset_choices()

    def _mode_changed(self, *_: Any) -> None:
        from napari_reflao.network.spec import DEFAULT_MODELS

        mode = self.params.mode.value
        self.params.mapping.enabled = mode == "guide_star"
        if self.params.model.value.strip() in ("", *DEFAULT_MODELS.values()):
            self.params.model.value = DEFAULT_MODELS[mode]  # a default follows the mode

    @gui_slot
    def _on_model_ready(self, path: str) -> None:
        """A model trained in the viewer becomes the model, when it fits the mode."""
        preset, mode = model_preset(path), self.params.mode.value
        fits = preset_mode(preset)
        if fits is not None and fits != mode:
            self.status.setText(
                f"newly trained {wrap_path(path)} is a {preset} ({MODE_NAMES[fits]}) network: "
                f"kept the {MODE_NAMES[mode]} model; switch Mode to use it")
            return
        self.params.model.value = path
        self.status.setText(f"model: the newly trained {wrap_path(path)}")

    @gui_slot
    def _on_microscope(self) -> None:
        self._cache.pop(False, None)  # a new core state: forget the microscope's corrector
        self.clear_results()  # they belonged to the old rig
        self._on_busy(self.runner.is_busy)

    def clear_results(self) -> None:
        """Forget and clear what the last actions showed: estimate, table, bars, layers."""
        self.estimate = self.loop_result = self.correction_result = None
        self.before = self.after = None
        self.metrics.clearContents()
        self.bars.show_coefficients({}, title="predicted aberration")
        if self.viewer is not None:
            for name in (*PREDICTION_LAYERS, *FOCUS_LAYERS, *TWO_PHOTON_LAYERS):
                if name in self.viewer.layers:
                    self.viewer.layers.remove(name)
        scope = self.rig.microscope
        self.status.setText("" if scope is not None else
                            f"no microscope: {self.rig.problem}. Load a config in the "
                            "Microscope widget, or predict from a focus-stack layer")

    @gui_slot
    def _on_history(self) -> None:
        self._on_busy(self.runner.is_busy)

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        from_layer = not isinstance(self.source.value, str)
        self.predict_button.enabled = (ok or from_layer) and not busy
        self.predict_button.tooltip = None if ok or from_layer else (
            "load a config in the Microscope widget first, or choose a focus-stack layer "
            "under Stack")
        for b in (self.loop_button, self.correct_button, self.apply_button):
            b.enabled = ok and not busy
            b.tooltip = None if ok else "load a config in the Microscope widget first"
        self.apply_button.enabled = ok and not busy and self.estimate is not None
        if ok and self.estimate is None:
            self.apply_button.tooltip = "predict (or load a prediction) first"
        history = self.rig.history
        self.revert_button.enabled = ok and not busy and bool(history)
        self.revert_button.tooltip = (f"undo the last action: {history[-1]}" if history
                                      else "nothing to undo")
        self.cancel_button.enabled = busy

    # ------------------------------------------------------------------ corrector
    def _corrector_for(self, form: dict[str, Any], still: bool = False) -> Corrector:
        """The Corrector for the form's model and mode on the rig's microscope.

        Loaded on first use and kept (with its undo steps) while the model file, the mode and
        the microscope stay the same; runs on the worker thread. ``still``: the corrector of
        stacks from layers (through a flat SLM), kept apart from the microscope's.
        """
        from napari_reflao.correction import Corrector
        from napari_reflao.network import resolve_model_path

        rig = self.rig
        scope: Any = self._still if still else rig.require_microscope()
        path = Path(resolve_model_path(form["model"].strip() or "network2"))
        mode, mapping = form["mode"], form["mapping"]
        matrix = rig.correspondence if mode == "guide_star" and mapping == "matrix" else None
        if mode == "guide_star" and mapping == "matrix" and matrix is None:
            raise ValueError(
                "guide-star mode with the correspondence matrix needs a calibration: measure "
                "it in the Calibration widget first (or choose the point mapping)"
            )
        files = list(path.glob("*")) if path.is_dir() else [path] if path.exists() else []
        stamp = max((f.stat().st_mtime_ns for f in files), default=0)  # retrained: reload
        # the rig profile beside the config (Calibration widget / reflao calibrate rig): what
        # the refinement models; a new calibration makes a new corrector
        profile_path = None if still else profile_beside_config(rig.config_path)
        profile_stamp = profile_path.stat().st_mtime_ns if profile_path is not None else 0
        key = (id(scope), str(path.resolve()), stamp, mode, mapping, id(matrix),
               str(profile_path), profile_stamp)
        cached, cached_key = self._cache.get(still, (None, None))
        if cached is None or cached_key != key:
            from napari_reflao.optics import RigProfile

            profile = RigProfile.load(profile_path) if profile_path is not None else None
            cached = Corrector.from_model(scope, str(path), mode=mode, mapping=mapping,
                                          matrix=matrix, rig=profile)
            self._cache[still] = (cached, key)
        fits = preset_mode(getattr(getattr(cached, "spec", None), "preset", None))
        if fits is not None and fits != mode:  # refused above for network 3 in mirror mode
            self._mismatch = (f"{path.name} was trained for {MODE_NAMES[fits]} stacks, the mode "
                              f"is {MODE_NAMES[mode]}")
        else:
            self._mismatch = ""
        self._spec = (getattr(cached, "spec", None), path.name)
        # the gate is the corrector's setting, not its state: changed in place, undo kept
        cached.uncertainty_threshold = form["uncertainty_threshold"]
        # a stack from a layer came from an SLM state and axial position nobody recorded: the
        # fit would assume a flat SLM at focus, so the network reads it alone
        cached.use_refinement(bool(form.get("refine", True)) and not still)
        return cached

    @property
    def _corrector(self) -> Corrector | None:
        """The microscope's corrector (it holds the undo steps), once loaded."""
        return self._cache.get(False, (None, None))[0]

    def _focus(self, exc_rad: np.ndarray) -> FocusTruth | None:
        """The true excitation focus with ``exc_rad`` shown (``None`` on a real rig)."""
        from napari_reflao.truth import BenchTruth

        bench = self.rig.bench
        if bench is None:
            return None
        if self._truth is None or self._truth.bench is not bench:
            self._truth = BenchTruth(bench, self.rig.n_modes)
        scope = self.rig.microscope
        if scope is not None:  # what the SLM shows: the pattern over the system correction
            exc_rad = scope.exc_shown(exc_rad)
        try:
            return self._truth(exc_rad, focus_px=_FOCUS_CROP_PX)
        except ValueError as e:  # e.g. a phase too steep for the bench's pupil grid
            # the ground truth is a view of the simulation, not part of the action: n/a
            logger.warning("the simulated ground truth is not available: %s", e)
            return None

    def _counted(self, scope: Any, start: Any) -> tuple[Any, float]:
        """Frames since ``start`` (the microscope's counts) and their time on a rig (s)."""
        used = scope.counts - start
        return used, scope.rig_time_s(used)

    # ------------------------------------------------------------------ actions
    def predict(self) -> None:
        """Predict the aberrations from a fresh stack or the chosen layer (worker thread)."""
        form, rig, source = self.params.values(), self.rig, self.source.value
        if source != SNAP:
            try:
                stack = focus_stack_of(source, self.viewer.dims.point if self.viewer else None)
            except ValueError as e:
                return show_failure("Prediction", e)

            def from_layer(task: Task) -> Any:
                from napari_reflao.acquisition import FrameCounts

                estimate = self._corrector_for(form, still=True).estimate(stack)
                return estimate, None, None, (FrameCounts(), 0.0)  # no frame taken

            self.run_task("Prediction", from_layer, status=self.status,
                          working=f"predicting from {source.name} …",
                          on_done=lambda r: self._predicted(r, source))
            return

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)
            scope = rig.require_microscope()
            with rig.lock:
                start = scope.counts
                stack, shown = corr.acquire(), rig.exc_rad
                frames = self._counted(scope, start)
            return corr.estimate(stack), stack[0], self._focus(shown), frames

        self.run_task("Prediction", body, status=self.status, working="predicting …",
                      on_done=self._predicted)

    def _predicted(self, result: tuple[Any, np.ndarray | None, FocusTruth | None, Any],
                   layer: Any = None) -> Iterator[None]:
        """Show a prediction, a few layers per event-loop turn (the runner's steps)."""
        estimate, stack, before, frames = result
        self._set_frames(*frames)
        self.estimate, self.before, self.after = estimate, before, None
        exc_rms = float(rms_wavefront(estimate.exc_rad))
        self._set_metrics(0, before, exc_rms)
        self._set_metrics(1, None, None)
        self.status.setText(self._prediction_text(estimate, exc_rms, layer))
        self._on_busy(self.runner.is_busy)
        yield
        if stack is not None:
            for _ in show_stack_steps(self.viewer, stack):  # a layer a turn
                yield
        yield from self._show_estimate_steps(estimate, beside=layer)
        if before is not None:
            self._show_focus()

    def _prediction_text(self, estimate: Any, exc_rms: float, layer: Any) -> str:
        det = estimate.det_rad
        return (
            ("" if layer is None else f"from {layer.name} (taken as acquired through a flat "
             "SLM): ")
            + f"predicted excitation RMS {exc_rms:.3f} rad"
            + ("" if det is None else f", detection RMS {float(rms_wavefront(det)):.3f} rad")
            + (" (bars: ± one standard deviation)" if any(
                v is not None for v in _sigmas(estimate)) else "")
            + (". <b>Apply</b> displays the correction." if self.rig.microscope is not None
               else ". Load a config (Microscope widget) to apply it.")
            + (f" <b>Warning</b>: {self._mismatch}." if self._mismatch else "")
            + plausibility_note(estimate, self._spec[0], self._spec[1] or "the network")
        )

    def show_estimate(self, estimate: Any, beside: Any = None, title: str = "") -> None:
        """Show an estimate: phase layers (beside a layer, or in their place), bars (± σ)."""
        for _ in self._show_estimate_steps(estimate, beside, title):
            pass

    def _show_estimate_steps(self, estimate: Any, beside: Any = None, title: str = ""
                             ) -> Iterator[None]:
        """:meth:`show_estimate` in steps: the phase layers, then the bars."""
        self.estimate = estimate
        origin = None
        if beside is not None:  # right of the stack it came from, top-aligned
            first, last = np.asarray(beside.extent.world, float)[:, -2:]  # pixel centres
            origin = (first[0], last[1] + _LAYER_GAP_PX)
        show_phase_pair(self.viewer, PREDICTION_LAYERS, estimate.exc_rad, estimate.det_rad,
                        "prediction", origin=origin)
        yield
        exc_sigma, det_sigma = _sigmas(estimate)
        self.bars.show_coefficients(
            {"excitation": estimate.exc_rad, "detection": estimate.det_rad},
            title=title or "predicted aberration (SLM pattern included)",
            errors={"excitation": exc_sigma, "detection": det_sigma},
        )
        self._on_busy(self.runner.is_busy)
        yield

    def save(self, path: str | Path) -> Path:
        """Save the prediction: ``.json`` (with its uncertainty, when it has one) or ``.npy``.

        A ``.npy`` file is an SLM pattern whatever writes it (it has no room to say what it
        holds): the prediction's correction, its negation, goes there, so that *Load* of either
        file gives this prediction back and the SLM widget's *Load* displays the correction.
        """
        est = self.estimate
        if est is None:
            raise ValueError("no prediction to save: predict or load one first")
        from napari_reflao._util import to_plain

        det = est.det_rad if est.det_rad is not None else np.zeros_like(est.exc_rad)
        if Path(path).suffix.lower() == ".npy":
            p = save_coefficients(path, -np.asarray(est.exc_rad), -np.asarray(det),
                                  content="pattern")
            self.status.setText(f"correction (the negated prediction) saved to {wrap_path(p)}")
            return p
        exc_sigma, det_sigma = _sigmas(est)
        p = save_coefficients(path, est.exc_rad, det, content="prediction",
                              exc_sigma_rad=to_plain(exc_sigma), det_sigma_rad=to_plain(det_sigma))
        self.status.setText(f"prediction saved to {wrap_path(p)}")
        return p

    def load(self, path: str | Path) -> None:
        """Load a prediction, or an SLM pattern (a correction: its negation is loaded).

        What a file holds is the file's to say (``content``; a ``.npy`` is always an SLM
        pattern), never its suffix's: the same pattern saved as ``.json`` and ``.npy`` loads as
        the same estimate.
        """
        from napari_reflao.correction import Estimate

        p = Path(path)
        f = read_coefficients(p)
        exc, det = f.exc_rad, f.det_rad
        prediction = f.content == "prediction"
        if not prediction:  # an SLM pattern: a correction is the negated aberration
            exc, det = -exc, -det
        est = Estimate(exc, det if np.any(det) else None)
        self.before = self.after = None
        self.show_estimate(est, title=f"loaded from {p.name}" + (
            "" if prediction else " (the negated correction)"))
        what = "prediction" if prediction else "SLM pattern (its negation, the prediction)"
        self.status.setText(f"loaded {what} {wrap_path(p)}: <b>Apply</b> displays "
                            "its correction")

    def apply(self) -> None:
        """Display the negated prediction on top of what the SLM shows (worker thread)."""
        if self.estimate is None:
            return show_failure("Apply", ValueError("predict (or load a prediction) first"))
        estimate, rig, form = self.estimate, self.rig, self.params.values()

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)
            with rig.step("Apply"):
                shown = corr.apply(estimate, detection=form["detection"], gain=form["gain"])
            return self._focus(shown)

        self.run_task("Applying the correction", body, status=self.status, slm_step=True,
                      working="applying …",
                      on_done=lambda m: self._now(m, "correction applied"))

    def revert(self) -> None:
        """Undo the last action on the SLM (any widget's, :meth:`Rig.undo`; worker thread).

        The SLM shows exactly what it showed before that action: both halves and the pupil
        geometry.
        """
        rig = self.rig

        def body(task: Task) -> Any:
            name = rig.undo()
            return name, self._focus(rig.exc_rad)

        def done(result: tuple[str | None, FocusTruth | None]) -> None:
            name, metrics = result
            self._now(metrics, "nothing to undo" if name is None else
                      f"undone: {name} (the SLM shows what it showed before)")

        self.run_task("Revert", body, status=self.status, working="reverting …", on_done=done)

    def closed_loop(self) -> None:
        """Predict and correct until the predicted residual stops falling (worker thread)."""
        rig, form = self.rig, self.params.values()

        def body(task: Task) -> Any:
            corr = self._corrector_for(form)

            def progress(done: int, total: int) -> None:
                task.check()
                task.report(("update", self._focus(rig.exc_rad), done, total))

            def frames_taken(counts: Any) -> None:  # where a cancel stops it, at once
                task.check()

            with rig.step("Closed loop") as scope, scope.watching(frames_taken):
                start = scope.counts
                signal = None
                if form["watch_signal"]:
                    from napari_reflao.correction import TwoPhotonSignal

                    signal = TwoPhotonSignal(scope).snap  # refuses a rig without a detector
                task.report(("start", self._focus(rig.exc_rad)))
                result = corr.closed_loop(
                    form["max_iterations"], gain=form["gain"],
                    detection=True if form["detection"] else None,  # None: the network's default
                    progress=progress, signal=signal,
                )
                frames = self._counted(scope, start)
            return result, self._focus(result.correction_rad), frames

        if self.run_task("Closed-loop correction", body, status=self.status, slm_step=True,
                         working="closed loop …", bar=self.progress,
                         on_progress=self._loop_step, on_done=self._loop_done):
            set_progress(self.progress, 0, form["max_iterations"])
            self.progress.native.setFormat("%v / %m updates")

    def _loop_step(self, item: tuple[Any, ...]) -> None:
        what, metrics, *done = item
        if what == "start":
            self.before, self.after = metrics, None
            self._set_metrics(0, metrics, None)
            self._set_metrics(1, None, None)
            if metrics is not None:
                self._show_focus()
        elif what == "frames":
            set_progress(self.progress, done[0])
        else:
            set_progress(self.progress, *done)
            self._now(metrics, "closed loop: correction updated")

    def _loop_done(self, result: tuple[Any, FocusTruth | None, Any]) -> None:
        loop, metrics, frames = result
        self.loop_result = loop
        self._set_frames(*frames)
        self._now(metrics, "")
        if loop.residual_rms_rad:  # the network's first and last readings of what is left
            self._set_metrics(0, self.before, float(loop.residual_rms_rad[0]))
            self._set_metrics(1, metrics, float(loop.residual_rms_rad[-1]))
        res = ", ".join(f"{r:.3f}" for r in loop.residual_rms_rad)
        self.bars.show_coefficients({"excitation correction": loop.correction_rad},
                                    title="excitation correction displayed")
        watched = ""
        if loop.signal_measurements:
            sig = " → ".join(f"{v:.3g}" for v in loop.signal_history)
            watched = (f"; two-photon signal {sig} counts/px"
                       + (" (one more update lowered it and was taken back)"
                          if loop.stopped_by == "signal" else ""))
        self.status.setText(
            f"closed loop: {loop.iterations} updates from {loop.stacks_used} stacks in "
            f"{loop.elapsed_s:.1f} s; predicted residual RMS per iteration: {res} rad{watched}"
        )

    def correct(self) -> None:
        """Run the chosen method (*Method*) from what the SLM shows (worker thread)."""
        rig, form = self.rig, self.params.values()

        def body(task: Task) -> Any:
            from napari_reflao.correction import (
                DarkFrameError,
                TwoPhotonSignal,
                apply_visible,
                hybrid_correct,
                loop_and_search,
            )
            from napari_reflao.demo import choose_method

            corr = self._corrector_for(form)
            scope = rig.require_microscope()
            method = choose_method(form["method"], scope, form["mode"] == "guide_star")

            def frames_taken(counts: Any) -> None:  # progress, and where a cancel stops it
                task.check()
                task.report(("frames", None, (counts - start).frames))

            def run(method: str) -> tuple[HybridResult | Estimate, str]:
                result: HybridResult | Estimate
                if method == "hybrid" and form["mode"] == "guide_star":
                    result = loop_and_search(corr, TwoPhotonSignal(scope),
                                             loop_iterations=form["max_iterations"])
                    assert result.loop is not None
                    kept = result.loop.iterations
                    note = (f"hybrid: the network's watched loop ({kept} "
                            f"update{'' if kept == 1 else 's'} kept" + uncertain_note(corr)
                            + "); two-photon search of " + noll_ranges(result.search_modes))
                elif method == "hybrid":
                    result = hybrid_correct(corr, TwoPhotonSignal(scope))
                    note = ("hybrid: the network for " + modes_text(result.network_modes)
                            + uncertain_note(corr)
                            + "; two-photon search of " + modes_text(result.search_modes)
                            + f" ({result.search_name})"
                            + ("" if result.note is None else "; " + result.note))
                else:
                    est = corr.estimate(corr.acquire())
                    if form["mode"] == "mirror":
                        _, left = apply_visible(corr, est, detection=form["detection"])
                        note = ("network alone; left alone (a reflected stack cannot see them): "
                                + modes_text(left) + uncertain_note(corr))
                    else:
                        corr.apply(est, detection=form["detection"])
                        note = "network alone" + uncertain_note(corr)
                    result = est
                return result, note

            with rig.hold():  # the views before and after, outside the step's count
                views: dict[str, Any] = {"two_photon_before": _two_photon(scope)}
                start = scope.counts
                with rig.step(f"Correct ({form['method']})"), scope.watching(frames_taken):
                    task.report(("start", self._focus(rig.exc_rad)))
                    fallback = ""
                    try:  # part of the step; a failure restores what it started from
                        with scope.transaction(method):
                            result, note = run(method)
                    except DarkFrameError:
                        if method != "hybrid" or form["method"] != "auto":
                            raise
                        # the default sample (a mirror) does not fluoresce: no signal to
                        # search on
                        fallback = ("auto: the two-photon frame is dark (the sample does not "
                                    "fluoresce), so the network alone; ")
                        result, note = run("network")
                    frames = self._counted(scope, start)
                views["stack_after"] = _view(scope.snap_stack)
                views["two_photon_after"] = _two_photon(scope)
            return result, self._focus(rig.exc_rad), frames, fallback + note, views

        if self.run_task("Correction", body, status=self.status, slm_step=True,
                         working="correcting …", bar=self.progress,
                         on_progress=self._loop_step, on_done=self._corrected):
            expected = _expected_frames(self.rig, self.params.values())
            set_progress(self.progress, 0, expected)
            self.progress.native.setFormat(f"%v frames (about {expected})")

    def _corrected(self, result: tuple[Any, FocusTruth | None, Any, str, dict[str, Any]]
                   ) -> Iterator[None]:
        """Show a correction's outcome, a few layers per event-loop turn (the runner's steps)."""
        res, metrics, frames, note, views = result
        self.correction_result = res
        if views["stack_after"] is not None:  # the cameras with the correction on
            show_stack(self.viewer, views["stack_after"])
            yield
        self._show_two_photon(views["two_photon_before"], views["two_photon_after"])
        yield
        self.bars.show_coefficients({"excitation correction": self.rig.exc_rad},
                                    title="excitation correction displayed")
        self._set_frames(*frames)
        used, rig_s = frames
        set_progress(self.progress, used.frames, used.frames)
        self.progress.native.setFormat("%v frames")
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

    def _show_two_photon(self, before: np.ndarray | None, after: np.ndarray | None) -> None:
        """The two-photon detector's frames before and after, side by side, on one scale."""
        frames = [f for f in (before, after) if f is not None]
        if not frames:
            return
        top = max(float(max(f.max() for f in frames)), 1.0)
        for k, frame in enumerate((before, after)):
            if frame is None:
                continue
            zoom = TWO_PHOTON_WIDTH_PX / frame.shape[-1]
            show_image(self.viewer, TWO_PHOTON_LAYERS[k], frame, colormap="inferno",
                       contrast_limits=(0.0, top), scale=(zoom, zoom),
                       translate=place("two_photon", 0, k * (TWO_PHOTON_WIDTH_PX + 8)))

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


def _view(snap: Any) -> Any:
    """What ``snap()`` gives, or ``None`` when it fails (a view, not part of the action)."""
    try:
        return snap()
    except Exception as e:
        logger.warning("a view after the correction could not be taken: %s", e)
        return None


def _two_photon(scope: Any) -> np.ndarray | None:
    """One two-photon frame (``None`` without a detector or when it fails)."""
    return None if scope.two_photon is None else _view(scope.snap_two_photon)


def _expected_frames(rig: Any, form: dict[str, Any]) -> int:
    """About how many frames *Correct* takes with the form's settings (the progress bar's end).

    At the defaults, measured on the simulated rig: the hybrid at most 45 (its frame budget),
    the watched loop and search about 27 camera + 65 two-photon frames, the network alone one
    stack.
    """
    scope = rig.microscope
    planes = 3 if scope is None else int(scope.n_planes)
    if form["method"] == "network" or scope is None or scope.two_photon is None:
        return planes
    if form["mode"] == "guide_star":
        return 3 * planes * int(form["max_iterations"]) + 65
    return 45


def _sigmas(estimate: Any) -> tuple[Any, Any]:
    """An estimate's per-mode standard deviations (exc, det), where its network gives them."""
    return getattr(estimate, "exc_sigma_rad", None), getattr(estimate, "det_sigma_rad", None)
