"""Calibration: SLM-half centring and the excitation<->detection correspondence matrix."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from qtpy.QtWidgets import (
    QComboBox,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QVBoxLayout,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    button,
    float_box,
    form,
    gui_slot,
    hbox,
    int_box,
    path_row,
    status_label,
)
from napari_reflao._widgets._plots import HeatmapCanvas

if TYPE_CHECKING:
    from collections.abc import Callable

    from napari_reflao._widgets._tasks import Task

__all__ = ["CalibrationWidget", "deviation_from_parity"]

HALVES = {"exc": "excitation (left)", "det": "detection (right)"}
_CENTRE = {"exc": ("ExcCentreX_px", "ExcCentreY_px"), "det": ("DetCentreX_px", "DetCentreY_px")}


def deviation_from_parity(matrix: np.ndarray) -> float:
    """How far a correspondence matrix is from an inverting reflector's ``diag((-1)^m)``.

    ``|M - diag((-1)^m)| / |diag((-1)^m)|`` over modes Z2..ZJ (Frobenius norms); 0 is ideal.
    """
    from napari_reflao.optics import parity_vector

    m = np.asarray(matrix, float)[1:, 1:]
    ideal = np.diag(parity_vector(m.shape[0] + 1)[1:])
    return float(np.linalg.norm(m - ideal) / np.linalg.norm(ideal))


class CalibrationWidget(ReflaoWidget):
    """Centre each SLM half on the pupil and measure the correspondence matrix.

    *Centring* (``napari_reflao.correction.centre_slm_half``) scans a centre-symmetric pattern
    across one half until the reflected focus is point-symmetric and leaves the half's centre
    at the value found; the centres can also be typed in. *Correspondence* displays random
    excitation modulations on a mirror and reads them with a detection network (Network 3):
    the least-squares matrix ``d = M e`` is drawn as a heatmap (an inverting reflector gives
    ``diag((-1)^m)``) and becomes the Correction widget's guide-star mapping. Both run on the
    rig's microscope and hold the rig's lock for their whole length.
    """

    def _build(self) -> None:
        # ---- centring
        self.half = QComboBox()
        for key, text in HALVES.items():
            self.half.addItem(text, key)
        self.half.currentIndexChanged.connect(self._show_centre)
        self.centre_x = float_box(-10000.0, 10000.0, 0.0, suffix=" px", tracking=False)
        self.centre_y = float_box(-10000.0, 10000.0, 0.0, suffix=" px", tracking=False)
        for w in (self.centre_x, self.centre_y):
            w.valueChanged.connect(self._set_centre)
        centre_row = QHBoxLayout()
        centre_row.addWidget(QLabel("x"))
        centre_row.addWidget(self.centre_x)
        centre_row.addWidget(QLabel("y"))
        centre_row.addWidget(self.centre_y)
        self.search = float_box(1.0, 500.0, 24.0, suffix=" px")
        self.steps = int_box(3, 51, 9, step=2)
        self.rounds = int_box(1, 10, 2)
        self.amplitude = float_box(0.1, 50.0, 4.0, suffix=" rad")
        self.centre_button = button("Centre", self.centre)
        self.centring_status = status_label()
        cbox = QGroupBox("SLM centring")
        cl = QVBoxLayout(cbox)
        cl.addLayout(form(
            ("Half", self.half),
            ("Pupil centre", centre_row),
            ("Search ±", self.search),
            ("Steps per line", self.steps),
            ("Rounds", self.rounds),
            ("Pattern (Z11)", self.amplitude),
            ("", self.centre_button),
        ))
        cl.addWidget(self.centring_status)

        # ---- correspondence
        self.model = QLineEdit("network3")
        self.model.setToolTip("a detection network (preset network3): model folder or name")
        self.modulations = int_box(2, 100_000, 200)
        self.scale = float_box(0.01, 3.0, 0.25, decimals=3)
        self.seed = int_box(0, 2**31 - 1, 0)
        self.measure_button = button("Measure", self.measure)
        self.save_button = button("Save…", lambda: self.with_file(
            "Saving the matrix", self.save, "Save matrix", "JSON (*.json)",
            save_as="correspondence.json"))
        self.load_button = button("Load…", lambda: self.with_file(
            "Loading the matrix", self.load, "Load matrix", "JSON (*.json)"))
        self.heatmap = HeatmapCanvas(self)
        self.matrix_status = status_label()
        mbox = QGroupBox("Correspondence matrix")
        ml = QVBoxLayout(mbox)
        ml.addLayout(form(
            ("Network 3", path_row(self.model, "Network 3 model folder")),
            ("Modulations", self.modulations),
            ("Recipe scale", self.scale),
            ("Seed", self.seed),
        ))
        ml.addLayout(hbox(self.measure_button, self.save_button, self.load_button))
        ml.addWidget(self.heatmap, 1)
        ml.addWidget(self.matrix_status)

        self.progress = QProgressBar()
        self.cancel_button = button("Cancel", self.runner.cancel)
        bottom = hbox(self.cancel_button)
        bottom.insertWidget(0, self.progress, 1)

        lay = self.box
        lay.addWidget(cbox)
        lay.addWidget(mbox, 1)
        lay.addLayout(bottom)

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
        self._show_centre()
        self._on_busy(self.runner.is_busy)

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        for b in (self.centre_button, self.measure_button):
            b.setEnabled(ok and not busy)
        for w in (self.centre_x, self.centre_y):
            w.setEnabled(ok and not busy)
        self.cancel_button.setEnabled(busy)

    def _show_centre(self) -> None:
        scope = self.rig.microscope
        if scope is None:
            self.centring_status.setText(f"no microscope: {self.rig.problem}")
            return
        if self.centring_status.text().startswith("no microscope"):  # a config was loaded
            self.centring_status.setText(f"SLM {scope.slm}: ready to centre")
        g = scope.layout.geometry(self.half.currentData())
        for w, v in ((self.centre_x, g.centre_x_px), (self.centre_y, g.centre_y_px)):
            w.blockSignals(True)
            w.setValue(float(v))
            w.blockSignals(False)

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is not None and device == scope.slm and prop in _CENTRE[self.half.currentData()]:
            self._show_centre()

    @gui_slot
    def _on_model_ready(self, path: str) -> None:
        from napari_reflao.network import load_model

        try:  # a newly trained detection network is the natural default
            _, spec = load_model(path)
        except Exception:
            return
        if spec.outputs == ("det",):
            self.model.setText(path)

    def _set_centre(self) -> None:
        scope = self.rig.microscope
        if scope is None:
            return
        px, py = _CENTRE[self.half.currentData()]

        def write() -> None:
            self.core.setProperty(scope.slm, px, self.centre_x.value())
            self.core.setProperty(scope.slm, py, self.centre_y.value())

        self.on_devices("Setting the pupil centre", write, self._show_centre)

    # ------------------------------------------------------------------ centring
    def centre(self) -> None:
        """Centre the chosen half on the pupil (worker thread)."""
        from napari_reflao.correction import centre_slm_half

        half = self.half.currentData()
        kwargs: dict[str, Any] = {"search_px": self.search.value(), "steps": self.steps.value() | 1,
                  "rounds": self.rounds.value(), "amplitude_rad": self.amplitude.value()}
        rig = self.rig

        def body(task: Task) -> Any:
            with rig.lock:
                return centre_slm_half(rig.require_microscope(), half,
                                       progress=_reporter(task), **kwargs)

        self.progress.setRange(0, 0)  # busy until the first stack says how many come
        self.progress.setValue(0)
        self.centring_status.setText(f"centring the {HALVES[half]} half …")
        self.runner.start(f"Centring the {half} SLM half", body, on_progress=self._progress,
                          on_done=self._centred)

    def _progress(self, item: tuple[int, int]) -> None:
        done, total = item
        self.progress.setRange(0, total)
        self.progress.setValue(done)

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
        """Measure the correspondence matrix with a detection network (worker thread)."""
        from napari_reflao.correction import measure_correspondence

        name = self.model.text().strip() or "network3"
        k, scale, seed = self.modulations.value(), self.scale.value(), self.seed.value()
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

            with rig.lock:
                m, _exc, _det = measure_correspondence(
                    rig.require_microscope(), predict_det, k, n_modes=spec.n_modes, scale=scale,
                    seed=seed, progress=_reporter(task),
                )
            return m

        self.progress.setRange(0, k)
        self.progress.setValue(0)
        self.matrix_status.setText(f"displaying {k} excitation modulations …")
        self.runner.start("Correspondence matrix", body, on_progress=self._progress,
                          on_done=lambda m: self.set_matrix(m, f"measured ({k} modulations)"))

    def set_matrix(self, matrix: np.ndarray, origin: str = "") -> None:
        """Show a correspondence matrix and hand it to the Correction widget."""
        self.matrix = np.asarray(matrix, float)
        self.rig.correspondence = self.matrix
        self.rig.correspondence_ready.emit(self.matrix)
        self._show_matrix(self.matrix, origin)

    def _show_matrix(self, matrix: np.ndarray, origin: str) -> None:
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


def _reporter(task: Task) -> Callable[[int, int], None]:
    """A calibration's ``progress(done, total)`` hook: to the progress bar, and where to stop."""

    def progress(done: int, total: int) -> None:
        task.check()
        task.report((done, total))

    return progress
