"""Calibration: SLM-half centring and the excitation<->detection correspondence matrix."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from qtpy.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import gui_slot, status_label
from napari_reflao._widgets._plots import HeatmapCanvas
from napari_reflao._widgets._rig import RigMicroscope

if TYPE_CHECKING:
    import napari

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

    *Centring* (``napari_reflao.calibration.centre_slm_half``) scans a centre-symmetric pattern
    across one half until the reflected focus is point-symmetric and leaves the half's centre
    at the value found; the centres can also be typed in. *Correspondence* displays random
    excitation modulations on a mirror and reads them with a detection network (Network 3):
    the least-squares matrix ``d = M e`` is drawn as a heatmap (an inverting reflector gives
    ``diag((-1)^m)``) and becomes the Correction widget's guide-star mapping.
    """

    def __init__(
        self,
        napari_viewer: napari.viewer.Viewer | None = None,
        *,
        mmcore: Any = None,
        parent: QWidget | None = None,
    ) -> None:
        super().__init__(napari_viewer, mmcore=mmcore, parent=parent)
        # ---- centring
        self.half = QComboBox()
        for key, text in HALVES.items():
            self.half.addItem(text, key)
        self.half.currentIndexChanged.connect(self._show_centre)
        self.centre_x = QDoubleSpinBox()
        self.centre_y = QDoubleSpinBox()
        for w in (self.centre_x, self.centre_y):
            w.setRange(-10000.0, 10000.0)
            w.setDecimals(2)
            w.setSuffix(" px")
            w.setKeyboardTracking(False)
            w.valueChanged.connect(self._set_centre)
        centre_row = QHBoxLayout()
        centre_row.addWidget(QLabel("x"))
        centre_row.addWidget(self.centre_x)
        centre_row.addWidget(QLabel("y"))
        centre_row.addWidget(self.centre_y)
        self.search = QDoubleSpinBox()
        self.search.setRange(1.0, 500.0)
        self.search.setValue(24.0)
        self.search.setSuffix(" px")
        self.steps = QSpinBox()
        self.steps.setRange(3, 51)
        self.steps.setSingleStep(2)
        self.steps.setValue(9)
        self.rounds = QSpinBox()
        self.rounds.setRange(1, 10)
        self.rounds.setValue(2)
        self.amplitude = QDoubleSpinBox()
        self.amplitude.setRange(0.1, 50.0)
        self.amplitude.setValue(4.0)
        self.amplitude.setSuffix(" rad")
        self.centre_button = QPushButton("Centre")
        self.centre_button.clicked.connect(self.centre)
        cform = QFormLayout()
        cform.addRow("Half", self.half)
        cform.addRow("Pupil centre", centre_row)
        cform.addRow("Search ±", self.search)
        cform.addRow("Steps per line", self.steps)
        cform.addRow("Rounds", self.rounds)
        cform.addRow("Pattern (Z11)", self.amplitude)
        cform.addRow("", self.centre_button)
        self.centring_status = status_label()
        cbox = QGroupBox("SLM centring")
        cl = QVBoxLayout(cbox)
        cl.addLayout(cform)
        cl.addWidget(self.centring_status)

        # ---- correspondence
        self.model = QLineEdit("network3")
        self.model.setToolTip("a detection network (preset network3): model folder or name")
        browse = QPushButton("…")
        browse.clicked.connect(self._browse)
        model_row = QHBoxLayout()
        model_row.addWidget(self.model, 1)
        model_row.addWidget(browse)
        self.modulations = QSpinBox()
        self.modulations.setRange(2, 100_000)
        self.modulations.setValue(200)
        self.scale = QDoubleSpinBox()
        self.scale.setRange(0.01, 3.0)
        self.scale.setDecimals(3)
        self.scale.setValue(0.25)
        self.seed = QSpinBox()
        self.seed.setRange(0, 2**31 - 1)
        self.measure_button = QPushButton("Measure")
        self.measure_button.clicked.connect(self.measure)
        self.save_button = QPushButton("Save…")
        self.save_button.clicked.connect(self._save_dialog)
        self.load_button = QPushButton("Load…")
        self.load_button.clicked.connect(self._load_dialog)
        mform = QFormLayout()
        mform.addRow("Network 3", model_row)
        mform.addRow("Modulations", self.modulations)
        mform.addRow("Recipe scale", self.scale)
        mform.addRow("Seed", self.seed)
        mbuttons = QGridLayout()
        mbuttons.addWidget(self.measure_button, 0, 0)
        mbuttons.addWidget(self.save_button, 0, 1)
        mbuttons.addWidget(self.load_button, 0, 2)
        self.heatmap = HeatmapCanvas(self)
        self.matrix_status = status_label()
        mbox = QGroupBox("Correspondence matrix")
        ml = QVBoxLayout(mbox)
        ml.addLayout(mform)
        ml.addLayout(mbuttons)
        ml.addWidget(self.heatmap, 1)
        ml.addWidget(self.matrix_status)

        self.progress = QProgressBar()
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.clicked.connect(self.runner.cancel)
        bottom = QHBoxLayout()
        bottom.addWidget(self.progress, 1)
        bottom.addWidget(self.cancel_button)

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
        try:
            with self.rig.lock:
                self.core.setProperty(scope.slm, px, self.centre_x.value())
                self.core.setProperty(scope.slm, py, self.centre_y.value())
        except Exception as e:
            from napari.utils.notifications import show_error

            from napari_reflao._widgets._tasks import describe_error

            show_error(f"Setting the pupil centre failed: {describe_error(e)}")
            self._show_centre()

    def _browse(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Network 3 model folder", self.model.text())
        if path:
            self.model.setText(path)

    # ------------------------------------------------------------------ centring
    def centre(self) -> None:
        """Centre the chosen half on the pupil (worker thread)."""
        from napari_reflao.calibration import centre_slm_half

        half = self.half.currentData()
        kwargs: dict[str, Any] = {"search_px": self.search.value(), "steps": self.steps.value() | 1,
                  "rounds": self.rounds.value(), "amplitude_rad": self.amplitude.value()}
        total = 2 + 2 * kwargs["rounds"] * kwargs["steps"]
        rig = self.rig

        def body(task: Task) -> Any:
            count = [0]

            def step(what: str) -> None:
                task.check()
                if what == "snap":
                    count[0] += 1
                    task.report((count[0], total))

            return centre_slm_half(RigMicroscope(rig, step), half, **kwargs)

        self.progress.setRange(0, total)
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
        from napari_reflao.calibration import measure_correspondence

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

            def progress(done: int, total: int) -> None:
                task.check()
                task.report((done, total))

            m, _exc, _det = measure_correspondence(
                RigMicroscope(rig, lambda what: task.check()), predict_det, k,
                n_modes=spec.n_modes, scale=scale, seed=seed, progress=progress,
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
        """Save the matrix (JSON, ``napari_reflao.calibration.save_matrix``)."""
        from napari_reflao.calibration import save_matrix

        if self.matrix is None:
            raise ValueError("no correspondence matrix to save: measure or load one first")
        return save_matrix(self.matrix, path, {"source": "napari-reflao Calibration widget"})

    def load(self, path: str | Path) -> None:
        """Load a matrix written by :meth:`save` / ``save_matrix``."""
        from napari_reflao.calibration import load_matrix

        self.set_matrix(load_matrix(path), f"from {Path(path).name}")

    def _save_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save matrix", "correspondence.json",
                                              "JSON (*.json)")
        if path:
            self._guarded("Saving the matrix", self.save, path)

    def _load_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load matrix", "", "JSON (*.json)")
        if path:
            self._guarded("Loading the matrix", self.load, path)

    @staticmethod
    def _guarded(what: str, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception as e:
            from napari.utils.notifications import show_error

            from napari_reflao._widgets._tasks import describe_error

            show_error(f"{what} failed: {describe_error(e)}")
