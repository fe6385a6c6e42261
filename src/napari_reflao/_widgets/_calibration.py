"""Calibration: SLM-half centring, the correspondence matrix, the rig profile.

The rig profile is the simulator fitted to this rig from stacks of known SLM patterns.
"""

from __future__ import annotations

import contextlib
import html
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from magicgui.widgets import FloatSpinBox, Label

from napari_reflao._forms import Param, calibration_params, centring_params
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import gui_slot, status_label, table, wrap_path
from napari_reflao._widgets._form import busy_progress, button, progress_bar, set_progress
from napari_reflao._widgets._plots import HeatmapCanvas

if TYPE_CHECKING:
    from collections.abc import Callable

    from napari_reflao._widgets._tasks import Task

__all__ = ["CalibrationWidget"]

MATRIX_FILE = Param("file", Path, "", label="Matrix file",
                    widget={"mode": "w", "filter": "JSON (*.json)"},
                    help="the correspondence matrix as JSON (save_matrix / load_matrix)")
RIG_COLUMNS = ["parameter", "start", "fitted", "± sigma", "unit"]
"""The rig profile table's columns; a parameter the fit could not identify is marked."""
HALVES = {"exc": "excitation (left)", "det": "detection (right)"}
_CENTRE = {"exc": ("ExcCentreX_px", "ExcCentreY_px"), "det": ("DetCentreX_px", "DetCentreY_px")}


class CalibrationWidget(ReflaoWidget):
    """Centre each SLM half on the pupil and measure the correspondence matrix.

    *Centring* (``napari_reflao.correction.centre_slm_half``) scans a centre-symmetric pattern
    across one half until the reflected focus is point-symmetric and leaves the half's centre
    at the value found; the centres can also be typed in. *Correspondence* displays random
    excitation modulations on a mirror and reads them with a detection network (Network 3):
    the least-squares matrix ``d = M e`` is drawn as a heatmap (an inverting reflector gives
    ``diag((-1)^m)``) and becomes the Correction widget's guide-star mapping. Both run on the
    rig's microscope as one step each (:meth:`Rig.step <napari_reflao.rig.Rig.step>`): a cancel
    or a failure shows again what the SLM showed before (both halves and the pupil centres),
    and the Correction widget's *Revert* undoes them; so does it a centre typed in.
    """

    def _build(self) -> None:
        # ---- centring
        self.centring_form = self.form(centring_params(), "centring")
        self.centring_form.half.changed.connect(self._show_centre)
        # the SLM device's calibration, not remembered: the device holds it
        self.centre_x, self.centre_y = (FloatSpinBox(min=-10000.0, max=10000.0, step=1.0,
                                                     label=f"Pupil centre {a} (px)",
                                                     gui_only=True) for a in "xy")
        for k, w in enumerate((self.centre_x, self.centre_y)):
            w.native.setKeyboardTracking(False)
            self.bind(w, "Setting the pupil centre",
                      cast("Callable[[Any], Any]", lambda v, k=k: self._type_centre(k, v)),
                      cast("Callable[[], Any]", lambda k=k: self._centre()[k]))
        self.centre_button = button("Centre", self.centre)
        self.centring_status = status_label()
        self.centring_form.extend([self.centre_x, self.centre_y])  # one column of fields
        self.add(Label(value="<b>SLM centring</b>"), self.centring_form, self.centre_button,
                 self.centring_status)

        # ---- correspondence
        self.matrix_form = self.form([*calibration_params(), MATRIX_FILE], "correspondence")
        self.add(Label(value="<b>Correspondence matrix</b>"), self.matrix_form)
        # Calibrate rig (the rig profile, below) shares the row: the dock must fit 1000 px
        self.rig_button = button(
            "Calibrate rig", self.calibrate_rig,
            "the rig profile: on a clean mirror at the focus, display known SLM patterns (a "
            "stack each), fit the rig profile to them, check it on held-out patterns; written "
            "beside the config only if it explains them better than the profile it started "
            "from")
        self.measure_button, _, self.cancel_button = self.buttons(
            ("Measure", self.measure), self.rig_button, ("Cancel", self.runner.cancel))
        self.save_button, self.load_button, _ = self.file_buttons(
            self.matrix_form, "the matrix", self.save, self.load)
        self.heatmap = HeatmapCanvas(self, height_in=2.6)
        self.matrix_status = status_label()
        self.matrix_status.setMinimumHeight(2 * self.matrix_status.fontMetrics().lineSpacing() + 4)
        self.progress = progress_bar("%p%")
        self.add(self.heatmap, stretch=1)
        self.add(self.matrix_status)

        # ---- rig profile (issue 26): the result of Calibrate rig
        self.rig_table = table(RIG_COLUMNS, None, stretch=0)
        self.rig_table.verticalHeader().setDefaultSectionSize(20)  # compact
        self.rig_table.setMinimumHeight(20 * 2 + 26)  # two rows, the rest scrolls
        self.rig_table.setToolTip("Calibrate rig: each fitted parameter of the rig profile")
        self.rig_status = status_label()
        self.rig_status.setMinimumHeight(2 * self.rig_status.fontMetrics().lineSpacing() + 4)
        self.add(self.rig_table, stretch=1)
        self.add(self.rig_status, self.progress)
        self.rig_result: Any = None
        self.rig_written: Path | None = None

        self.centring: Any = None
        self.matrix: np.ndarray | None = self.rig.correspondence
        if self.matrix is not None:
            self._show_matrix(self.matrix, "from an earlier calibration")
        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self.connect_signal(self.core.events.propertyChanged, self._on_property)
        self.connect_signal(self.rig.model_ready, self._on_model_ready)
        self._refresh()

    # ------------------------------------------------------------------ state
    @gui_slot
    def _refresh(self) -> None:
        """A config was loaded or unloaded: this rig's centres, matrix, and what was restored."""
        if self.rig.correspondence is not self.matrix:  # the matrix belongs to the rig
            self.matrix = self.rig.correspondence
            if self.matrix is None:
                self.heatmap.show_matrix(None)
                self.matrix_status.setText("")
            else:
                self._show_matrix(self.matrix, "restored with the config's calibration")
        if self.rig.microscope is not None:
            note = self.rig.calibration_note
            self.centring_status.setText(
                note[:1].upper() + note[1:] if note else
                "Ready to centre (no calibration saved for this config yet).")
        self._show_centre()
        self._on_busy(self.runner.is_busy)

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        for w in (self.centre_button, self.measure_button, self.rig_button, self.centre_x,
                  self.centre_y):
            w.enabled = ok and not busy
            w.tooltip = None if ok else "load a config in the Microscope widget first"
        self.cancel_button.enabled = busy

    def _centre_props(self) -> tuple[str, str]:
        return _CENTRE[self.centring_form.half.value]

    def _show_centre(self, *_: Any) -> None:
        scope = self.rig.microscope
        if scope is None:
            self.centring_status.setText(f"no microscope: {self.rig.problem}")
            return
        for w, v, prop in zip((self.centre_x, self.centre_y), self._centre(),
                              self._centre_props(), strict=True):
            if self.core.hasPropertyLimits(scope.slm, prop):  # the device's limits
                with w.changed.blocked():
                    w.min = self.core.getPropertyLowerLimit(scope.slm, prop)
                    w.max = self.core.getPropertyUpperLimit(scope.slm, prop)
            self.show_value(w, v)

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is not None and device == scope.slm and prop in self._centre_props():
            # later, not inside the emission: a Python device emits while it holds its lock
            # (a centre typed in here sets it on this thread) and _show_centre asks it again
            from qtpy.QtCore import QTimer

            QTimer.singleShot(0, self._show_centre)

    @gui_slot
    def _on_model_ready(self, path: str) -> None:
        from napari_reflao.network import load_model

        with contextlib.suppress(Exception):  # a new detection network is the natural default
            if load_model(path)[1].outputs == ("det",):
                self.matrix_form.set("model", path)

    def _centre(self) -> tuple[float, float]:
        """The chosen half's pupil centre (px) as the SLM device has it."""
        g = self.rig.require_microscope().layout.geometry(self.centring_form.half.value)
        return float(g.centre_x_px), float(g.centre_y_px)

    def _set_centre(self, axis: int, value: float) -> None:
        self.core.setProperty(self.rig.require_microscope().slm, self._centre_props()[axis], value)

    def _type_centre(self, axis: int, value: float) -> None:
        """A centre typed in: one step (undone by the Correction widget's *Revert*)."""
        with self.rig.step(f"pupil centre {'xy'[axis]} = {value:g} px"):
            self._set_centre(axis, value)

    # ------------------------------------------------------------------ centring
    def centre(self) -> None:
        """Centre the chosen half on the pupil (worker thread)."""
        from napari_reflao.correction import centre_slm_half

        kwargs = self.centring_form.values()
        half = kwargs.pop("half")
        kwargs["steps"] |= 1  # odd
        rig = self.rig

        def body(task: Task) -> Any:
            with rig.step(f"Centre the {half} half") as scope:
                return centre_slm_half(scope, half, progress=_reporter(task), **kwargs)

        if self.run_task(f"Centring the {half} SLM half", body, status=self.centring_status,
                         working=f"centring the {HALVES[half]} half …", bar=self.progress,
                         slm_step=True, on_progress=self._progress, on_done=self._centred):
            busy_progress(self.progress)  # until the first stack says how many come

    def _progress(self, item: tuple[int, int]) -> None:  # (done, total)
        set_progress(self.progress, *item)

    def _centred(self, result: Any) -> None:
        self.centring = result
        self._show_centre()
        x, y = result.centre_px
        dx, dy = result.moved_px
        self.centring_status.setText(
            f"{HALVES[result.half]} pupil centre <b>({x:.1f}, {y:.1f}) px</b>, moved "
            f"({dx:+.1f}, {dy:+.1f}) px; asymmetry {result.asymmetry_before:.3f} → "
            f"{result.asymmetry_after:.3f} ({result.stacks_used} stacks)"
        )

    # ------------------------------------------------------------------ correspondence
    def measure(self) -> None:
        """Measure the correspondence matrix with a detection network (worker thread).

        A near-singular measurement (``check_correspondence_matrix``: the smallest singular
        value below 0.1, or a condition number above 100) is refused, with the rig's matrix
        kept: measure again with more modulations.
        """
        from napari_reflao.correction import check_correspondence_matrix, measure_correspondence

        form = self.matrix_form.values()
        name = form["model"].strip() or "network3"
        k, scale, seed = form["n_modulations"], form["scale"], form["seed"]
        rig = self.rig

        def body(task: Task) -> Any:
            from napari_reflao.network import load_model, predict, resolve_model_path

            net, spec = load_model(resolve_model_path(name))
            if "det" not in spec.outputs:
                raise ValueError(
                    f"{name} predicts {', '.join(spec.outputs)} only; the correspondence "
                    "matrix needs a detection network (preset network3)"
                )

            def predict_det(stacks: np.ndarray) -> np.ndarray:
                return np.asarray(predict(net, spec, stacks)["det"])

            with rig.step("Measure the correspondence matrix") as scope:
                m, _exc, _det = measure_correspondence(
                    scope, predict_det, k, n_modes=spec.n_modes, scale=scale,
                    seed=seed, progress=_reporter(task),
                )
            # a near-singular measurement would blow estimates up: the rig keeps its matrix
            return check_correspondence_matrix(m, where=f"the measured matrix ({k} modulations)")

        if self.run_task("Correspondence matrix", body, status=self.matrix_status,
                         working=f"displaying {k} excitation modulations …", bar=self.progress,
                         slm_step=True, on_progress=self._progress,
                         on_done=lambda m: self.set_matrix(m, f"measured ({k} modulations)")):
            set_progress(self.progress, 0, k)

    def set_matrix(self, matrix: np.ndarray, origin: str = "") -> None:
        """Show a correspondence matrix and hand it to the Correction widget."""
        self.matrix = np.asarray(matrix, float)
        self.rig.set_correspondence(self.matrix)  # saved with the config's calibration
        self._show_matrix(self.matrix, origin)

    def _show_matrix(self, matrix: np.ndarray, origin: str) -> None:
        from napari_reflao.correction import deviation_from_parity

        j = matrix.shape[0]
        dev = deviation_from_parity(matrix)
        self.heatmap.show_matrix(matrix, title=f"d = M e, J = {j} ({origin})")
        self.matrix_status.setText(
            f"{j} x {j} matrix {origin}; distance from diag((-1)^m): {dev:.2f} "
            "(0 for an ideal inverting reflector)"
        )

    def save(self, path: str | Path) -> Path:
        """Save the matrix (JSON, ``napari_reflao.correction.save_matrix``)."""
        from napari_reflao.correction import save_matrix

        if self.matrix is None:
            raise ValueError("no correspondence matrix to save: measure or load one first")
        return save_matrix(self.matrix, path, {"source": "napari-reflao Calibration widget"})

    def load(self, path: str | Path) -> None:
        """Load a matrix written by :meth:`save` / ``save_matrix``."""
        from napari_reflao.correction import load_matrix

        self.set_matrix(load_matrix(path), f"from {Path(path).name}")


    # ------------------------------------------------------------------ rig profile
    def profile_path(self) -> Path:
        """Where the rig profile of the loaded config is written (and read as the start).

        ``napari_reflao.cli._rig.default_profile_path``: beside a user's config, or
        ``out/calibration/<stem>.rig.json`` for a shipped one -- where ``reflao calibrate rig``
        writes and ``reflao correct`` looks.
        """
        from napari_reflao.cli._rig import default_profile_path

        return default_profile_path(self.rig.config_path)

    def calibrate_rig(self, **options: Any) -> None:
        """Fit the rig profile on a mirror (``napari_reflao.correction.calibrate_rig``; worker).

        Starts from the config's profile where one was written, else the simulator's typical
        rig. ``options`` go to ``calibrate_rig`` (``modes``, ``n_heldout``, ``fit``,
        ``n_modes`` ...: a shorter calibration). One step: a cancel or a failure shows again
        what the SLM showed before. The profile is written only when it explains the held-out
        patterns better than the start (``result.improved``).
        """
        from napari_reflao.correction import calibrate_rig, calibration_patterns
        from napari_reflao.optics import RigProfile

        rig, target = self.rig, self.profile_path()
        n_heldout = int(options.get("n_heldout", 6))
        j = int(np.asarray(rig.exc_rad).size) if rig.microscope is not None else 28
        kw = {"modes": options["modes"]} if "modes" in options else {}
        total = calibration_patterns(j, **kw)[0].shape[0] + n_heldout

        def body(task: Task) -> Any:
            if target.is_file():
                start, origin = RigProfile.load(target), f"the profile in {target.name}"
            else:
                start, origin = RigProfile.typical(), "the typical rig"

            def progress(line: str) -> None:
                task.check()  # a cancel stops at the next pattern or fit step
                task.report(line)

            task.report(f"starting from {origin}")
            with rig.step("Calibrate the rig") as scope:
                out = calibrate_rig(scope, start, progress=progress, **options)
            written = None
            if out.improved:
                target.parent.mkdir(parents=True, exist_ok=True)
                written = out.profile.save(target)
            return out, origin, written

        if self.run_task("Rig calibration", body, status=self.rig_status,
                         working=f"calibrating the rig: {total} patterns, a stack each …",
                         bar=self.progress, slm_step=True, on_progress=self._rig_progress,
                         on_done=self._rig_calibrated):
            set_progress(self.progress, 0, total)
            self.rig_table.setRowCount(0)

    def _rig_progress(self, line: str) -> None:
        found = re.match(r"pattern (\d+)/(\d+)", line)
        if found:
            set_progress(self.progress, int(found[1]), int(found[2]))
        self.rig_status.setText(f"calibrating the rig: {html.escape(line)} …")

    def _rig_calibrated(self, result: tuple[Any, str, Path | None]) -> None:
        from qtpy.QtWidgets import QTableWidgetItem

        out, origin, written = result
        self.rig_result, self.rig_written = out, written
        rows = out.table()
        exc = out.excitation
        if exc is not None:  # the excitation's own aberration, measured on the two-photon signal
            rows += [{"name": f"exc_static_rad[Z{j}]", "start": 0.0,
                      "value": float(exc.exc_static_rad[j - 1]),
                      "sigma": float(exc.sigma_rad[j - 1]), "unit": "rad", "identified": True}
                     for j in exc.modes]
        self.rig_table.setRowCount(len(rows))
        for i, r in enumerate(rows):
            name = r["name"] + ("" if r["identified"] else " (not identified)")
            for k, text in enumerate((name, f"{r['start']:.4g}", f"{r['value']:.4g}",
                                      f"{r['sigma']:.2g}", r["unit"])):
                item = QTableWidgetItem(text)
                if not r["identified"]:
                    item.setToolTip("not identified by these patterns: kept near the start")
                self.rig_table.setItem(i, k, item)
        unidentified = [r["name"] for r in rows if not r["identified"]]
        chi2 = (f"held-out reduced chi-square <b>{out.heldout_reduced_chi2:.3f}</b> (the start's "
                f"{out.start_heldout_reduced_chi2:.3f}; the noise floor is 1)")
        bias = out.grid_bias_text()
        if bias:
            chi2 += f"; the fit grid's bias {html.escape(bias)}"
        if exc is not None:
            d = exc.to_dict()
            chi2 += (f"; the excitation's own aberration {d['rms_rad']:.2f} rad RMS, measured "
                     f"on the two-photon signal ({exc.frames} frames, signal x{exc.gain:.2f} "
                     "cancelled; in the pupil's frame"
                     + (f", its sigmas with the search's own error, replayed "
                        f"{d['replay']['replays']} times on the fitted rig" if "replay" in d
                        else "")
                     + "): Correct shows the pattern that cancels it beneath every pattern")
            if exc.curvature:
                from napari_reflao.correction import curvature_span

                span = curvature_span(exc.curvature)
                ratio = f", {span[0]:.2f}-{span[1]:.2f} x typical" if span else ""
                chi2 += (f"; the two-photon curvature of {len(exc.curvature)} modes measured "
                         f"({exc.curvature_frames} frames{ratio}): the searches step with it")
        else:
            missed = next((r for r in out.report if "not measured" in r), "")
            chi2 += ("; the excitation's own aberration was not measured"
                     + (f" ({html.escape(missed.partition(': ')[2])})" if missed else
                        " (no two-photon detector)"))
        if written is not None:
            self.rig_status.setText(f"<b>written</b> {wrap_path(written)}: {chi2}")
        else:
            self.rig_status.setText(
                "<b>nothing was written</b>: the fit explains the held-out patterns no better "
                f"than the start: {chi2}; check that the mirror is clean and in focus")
        self.rig_status.setToolTip(
            f"{out.frames} stacks and {out.two_photon_frames} two-photon frames "
            f"({out.rig_time_s:.1f} s on the rig), fitted in "
            f"{out.elapsed_s:.0f} s from {origin}; not identified: "
            + (", ".join(unidentified) if unidentified else "none"))
        top = int(self.progress.max)
        set_progress(self.progress, top, top)


def _reporter(task: Task) -> Callable[[int, int], None]:
    """A calibration's ``progress(done, total)`` hook: to the progress bar, and where to stop."""

    def progress(done: int, total: int) -> None:
        task.check()
        task.report((done, total))

    return progress
