"""SLM: both halves' phase as image layers, a Zernike coefficient editor, zero, load / save."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from qtpy.QtCore import Qt
from qtpy.QtWidgets import (
    QCheckBox,
    QDoubleSpinBox,
    QGridLayout,
    QHeaderView,
    QTableWidget,
    QTableWidgetItem,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    button,
    float_box,
    gui_slot,
    header,
    phase_image,
    place,
    show_image,
    status_label,
)
from napari_reflao.optics import noll_to_nm
from napari_reflao.slm import coefficient_vector

if TYPE_CHECKING:
    import napari

__all__ = [
    "PHASE_COLORMAP",
    "SLMWidget",
    "load_coefficients",
    "mode_name",
    "save_coefficients",
    "show_phase_pair",
]

PHASE_COLORMAP = "twilight"
"""Cyclic colormap for wrapped phase (0 and 2 pi look the same)."""
PHASE_SIZE_PX = 128
HALF_NAMES = ("exc_rad", "det_rad")
_NAMES = {
    2: "tip", 3: "tilt", 4: "defocus", 5: "oblique astigmatism", 6: "vertical astigmatism",
    7: "vertical coma", 8: "horizontal coma", 9: "vertical trefoil", 10: "oblique trefoil",
    11: "primary spherical", 22: "secondary spherical",
}


def mode_name(j: int) -> str:
    """``"Z4 defocus"``, or ``"Z12 (n=4, m=2)"`` for modes without a common name."""
    if j in _NAMES:
        return f"Z{j} {_NAMES[j]}"
    n, m = noll_to_nm(j)
    return f"Z{j} (n={n}, m={m})"


def show_phase_pair(
    viewer: napari.viewer.Viewer | None,
    names: tuple[str, str],
    exc_rad: np.ndarray | None,
    det_rad: np.ndarray | None,
    group: str = "slm",
) -> None:
    """Wrapped phase of (exc, det) coefficients in two image layers side by side, in place."""
    gap = PHASE_SIZE_PX + 8
    for k, (name, c) in enumerate(zip(names, (exc_rad, det_rad), strict=True)):
        if c is None:
            continue
        show_image(
            viewer, name, phase_image(c, PHASE_SIZE_PX), colormap=PHASE_COLORMAP,
            contrast_limits=(0.0, 2 * np.pi), translate=place(group, 0, k * gap),
            metadata={"coefficients_rad": np.asarray(c, float).tolist()},
        )


def save_coefficients(path: str | Path, exc_rad: np.ndarray, det_rad: np.ndarray) -> Path:
    """Write (exc, det) coefficients: ``.npy`` an array ``(2, J)``, ``.json`` named lists."""
    p = Path(path)
    pair = np.stack([np.asarray(exc_rad, float), np.asarray(det_rad, float)])
    if p.suffix.lower() == ".npy":
        np.save(p, pair)
    elif p.suffix.lower() == ".json":
        p.write_text(json.dumps({
            "kind": "napari-reflao SLM coefficients",
            "convention": "Zernike Noll j = 1..J, RMS-normalised, radians of phase",
            "exc_rad": pair[0].tolist(), "det_rad": pair[1].tolist(),
        }, indent=1) + "\n")
    else:
        raise ValueError(f"{p}: save coefficients as .npy or .json")
    return p


def load_coefficients(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read (exc, det) coefficients written by :func:`save_coefficients`.

    Also a ``(J,)`` or ``(2, J)`` ``.npy`` array (a single vector is the excitation).
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            d = json.loads(p.read_text())
            exc = np.asarray(d.get("exc_rad") or [0.0], float)
            det = np.asarray(d.get("det_rad") or [0.0], float)
        except (OSError, ValueError, AttributeError, TypeError) as e:
            raise ValueError(f"{p} is not a coefficients file: {e}") from None
    elif p.suffix.lower() == ".npy":
        a = np.load(p, allow_pickle=False)
        if a.ndim == 1:
            exc, det = a.astype(float), np.zeros(1)
        elif a.ndim == 2 and a.shape[0] == 2:
            exc, det = a[0].astype(float), a[1].astype(float)
        else:
            raise ValueError(f"{p}: expected a (J,) or (2, J) array, got {a.shape}")
    else:
        raise ValueError(f"{p}: load coefficients from .npy or .json")
    for name, v in (("exc_rad", exc), ("det_rad", det)):
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"{p}: {name} must be a finite list of numbers")
    return exc, det


class SLMWidget(ReflaoWidget):
    """Edit and display Zernike coefficients (Noll, radians) on both SLM halves.

    The editor and the layers ``SLM: excitation phase`` and ``SLM: detection phase`` follow
    what the SLM shows (the microscope's record: also a correction applied elsewhere, or a
    script's ``rig.microscope.display``): the phase over the pupil, wrapped to ``[0, 2 pi)``,
    with a cyclic colormap.
    """

    layer_names = ("SLM: excitation phase", "SLM: detection phase")

    def _build(self) -> None:
        n = self.rig.n_modes
        self.table = QTableWidget(n - 1, 3)
        self.table.setHorizontalHeaderLabels(["mode", "excitation (rad)", "detection (rad)"])
        header(self.table, horizontal=False).setVisible(False)
        header(self.table).setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.table.setMinimumHeight(220)
        self._spins: dict[tuple[int, int], QDoubleSpinBox] = {}
        for r, j in enumerate(range(2, n + 1)):
            item = QTableWidgetItem(mode_name(j))
            item.setFlags(item.flags() & ~Qt.ItemFlag.ItemIsEditable)
            self.table.setItem(r, 0, item)
            for half in (0, 1):
                spin = float_box(-50.0, 50.0, 0.0, decimals=3, step=0.1, tracking=False)
                spin.valueChanged.connect(self._edited)
                self.table.setCellWidget(r, half + 1, spin)
                self._spins[(half, j)] = spin

        self.apply_button = button("Apply", self.apply, "display the coefficients on the SLM")
        self.zero_button = button("Zero", self.zero, "flat SLM on both halves")
        self.read_button = button("Read back", self.read_back,
                                  "fit the coefficients to the frame the SLM holds")
        self.load_button = button("Load…", lambda: self.with_file(
            "Loading coefficients", self.load, "Load SLM coefficients",
            "Coefficients (*.json *.npy)"))
        self.save_button = button("Save…", lambda: self.with_file(
            "Saving coefficients", self.save, "Save SLM coefficients",
            "JSON (*.json);;NumPy (*.npy)", save_as="slm.json"))
        self.live_apply = QCheckBox("apply on edit")
        grid = QGridLayout()
        for k, b in enumerate((self.apply_button, self.zero_button, self.read_button)):
            grid.addWidget(b, 0, k)
        grid.addWidget(self.load_button, 1, 0)
        grid.addWidget(self.save_button, 1, 1)
        grid.addWidget(self.live_apply, 1, 2)
        self.status = status_label()

        lay = self.box
        lay.addWidget(self.table, 1)
        lay.addLayout(grid)
        lay.addWidget(self.status)

        self.connect_signal(self.rig.slm_changed, self._on_slm)
        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self._on_slm(self.rig.exc_rad, self.rig.det_rad)
        self._refresh()

    # ------------------------------------------------------------------ editor
    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """The editor's (exc, det) coefficients, ``(J,)`` radians each (piston 0)."""
        n = self.rig.n_modes
        out = np.zeros((2, n))
        for (half, j), spin in self._spins.items():
            out[half, j - 1] = spin.value()
        return out[0], out[1]

    def set_coefficients(self, exc_rad: Any, det_rad: Any) -> None:
        """Fill the editor (does not display; see :meth:`apply`)."""
        n = self.rig.n_modes
        for half, c in ((0, exc_rad), (1, det_rad)):
            v = coefficient_vector(c, n, HALF_NAMES[half])
            for j in range(2, n + 1):
                spin = self._spins[(half, j)]
                spin.blockSignals(True)
                spin.setValue(float(v[j - 1]))
                spin.blockSignals(False)
        self._preview()

    def _edited(self) -> None:
        if self.live_apply.isChecked():
            self.apply()
        else:
            self._preview()

    def _preview(self) -> None:
        exc, det = self.coefficients()
        show_phase_pair(self.viewer, self.layer_names, exc, det)

    # ------------------------------------------------------------------ actions
    def apply(self) -> None:
        """Display the editor's coefficients (worker thread; waits for the SLM to settle).

        While a display is in flight, a new request is queued (the latest edit wins), so that
        *apply on edit* keeps up with a spin box held down.
        """
        if self.runner.is_busy:
            self._pending = True
            return
        self._pending = False
        exc, det = self.coefficients()
        rig = self.rig
        self.runner.start("Displaying the SLM pattern", lambda task: rig.display(exc, det),
                          on_done=lambda _: self.status.setText("displayed"),
                          on_finally=self._after_display)

    _pending = False

    def _after_display(self) -> None:
        if self._pending:
            from qtpy.QtCore import QTimer

            QTimer.singleShot(0, self.apply)  # once the runner is idle

    def zero(self) -> None:
        """Flat SLM on both halves."""
        n = self.rig.n_modes
        self.set_coefficients(np.zeros(n), np.zeros(n))
        if self.rig.microscope is not None:
            self.apply()

    def read_back(self) -> None:
        """Fit the coefficients to the frame the SLM holds (worker thread)."""
        rig = self.rig
        self.runner.start("Reading the SLM frame", lambda task: rig.read_back(),
                          on_done=lambda _: self.status.setText("read back from the SLM frame"))

    def save(self, path: str | Path) -> Path:
        """Save the editor's coefficients (``.npy`` or ``.json``)."""
        p = save_coefficients(path, *self.coefficients())
        self.status.setText(f"saved {p.name}")
        return p

    def load(self, path: str | Path, *, apply: bool = True) -> None:
        """Load coefficients into the editor and (by default) display them."""
        exc, det = load_coefficients(path)
        n = self.rig.n_modes
        if max(exc.size, det.size) > n:
            from napari.utils.notifications import show_warning

            show_warning(f"{Path(path).name}: modes beyond Z{n} were dropped")
        self.set_coefficients(exc, det)
        self.status.setText(f"loaded {Path(path).name}")
        if apply and self.rig.microscope is not None:
            self.apply()

    # ------------------------------------------------------------------ state
    @gui_slot
    def _on_slm(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        if self._pending:  # newer edits are on their way to the SLM: keep them
            return
        self.set_coefficients(exc_rad, det_rad)

    @gui_slot
    def _refresh(self) -> None:
        scope = self.rig.microscope
        for b in (self.apply_button, self.read_button):
            b.setEnabled(scope is not None and not self.runner.is_busy)
        if scope is None:
            self.status.setText(f"editing only (no microscope: {self.rig.problem})")
        else:
            self.status.setText(f"SLM {scope.slm}")

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        for b in (self.apply_button, self.read_button, self.zero_button):
            b.setEnabled(not busy and (ok or b is self.zero_button))
