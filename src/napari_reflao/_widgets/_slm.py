"""SLM: both halves' phase as image layers, a Zernike coefficient editor, zero, save / load."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import Container, FloatSpinBox, Label

from napari_reflao._forms import Param
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import gui_slot, phase_image, place, show_image, status_label
from napari_reflao._widgets._form import row
from napari_reflao.optics import noll_to_nm
from napari_reflao.slm import coefficient_vector, read_coefficients, save_coefficients

if TYPE_CHECKING:
    import napari

__all__ = ["PHASE_COLORMAP", "SLMWidget", "mode_name", "show_phase_pair"]

PHASE_COLORMAP = "twilight"
"""Cyclic colormap for wrapped phase (0 and 2 pi look the same)."""
PHASE_SIZE_PX = 128
HALF_NAMES = ("exc_rad", "det_rad")
COEFFICIENT_RANGE_RAD = 50.0
"""The editor's limit of each coefficient (radians). A file beyond it is refused, not clipped;
what *Apply* displays passes the gate before the SLM (:attr:`SLMWidget.bounds`, 8 rad a mode by
default)."""
COEFFICIENT_FILTER = "Coefficients (*.json *.npy)"
SLM_PARAMS = [
    Param("apply_on_edit", bool, False, label="apply on edit",
          help="display every change at once (else: Apply)"),
    Param("file", Path, "", label="File", widget={"mode": "w", "filter": COEFFICIENT_FILTER},
          help='an SLM pattern: .json ({"exc_rad": [...], "det_rad": [...]}) or .npy ((2, J); '
               "(J,): excitation). A prediction (the Correction widget's .json) is loaded there"),
]
"""The SLM widget's form (the coefficients are the SLM's state, not remembered)."""
_NAMES = {
    2: "tip", 3: "tilt", 4: "defocus", 5: "oblique astigmatism", 6: "vertical astigmatism",
    7: "vertical coma", 8: "horizontal coma", 9: "vertical trefoil", 10: "oblique trefoil",
    11: "primary spherical", 22: "secondary spherical",
}
_SHORT = {5: "obl. astig.", 6: "vert. astig.", 7: "vert. coma", 8: "horiz. coma",
          9: "vert. trefoil", 10: "obl. trefoil", 11: "spherical", 22: "spherical 2"}


def mode_name(j: int, short: bool = False) -> str:
    """``"Z4 defocus"``, or ``"Z12 (n=4, m=2)"`` for modes without a common name.

    ``short``: ``"Z5 obl. astig."``, ``"Z12 (4, 2)"`` (the editor's column).
    """
    if short and j in _SHORT:
        return f"Z{j} {_SHORT[j]}"
    if j in _NAMES:
        return f"Z{j} {_NAMES[j]}"
    n, m = noll_to_nm(j)
    return f"Z{j} ({n}, {m})" if short else f"Z{j} (n={n}, m={m})"


def show_phase_pair(viewer: napari.viewer.Viewer | None, names: tuple[str, str],
                    exc_rad: np.ndarray | None, det_rad: np.ndarray | None, group: str = "slm",
                    origin: tuple[float, float] | None = None) -> None:
    """Wrapped phase of (exc, det) coefficients in two image layers side by side, in place.

    They sit in ``group``'s place, or with their corner at ``origin`` (world pixels; the
    layers move there, and into view).
    """
    from napari_reflao._widgets._view import keeper_for

    gap = PHASE_SIZE_PX + 8
    for k, (name, c) in enumerate(zip(names, (exc_rad, det_rad), strict=True)):
        if c is None:
            continue
        corner = place(group, 0, k * gap) if origin is None else (origin[0], origin[1] + k * gap)
        layer = show_image(
            viewer, name, phase_image(c, PHASE_SIZE_PX), colormap=PHASE_COLORMAP,
            contrast_limits=(0.0, 2 * np.pi), translate=corner,
            metadata={"coefficients_rad": np.asarray(c, float).tolist()},
        )
        if layer is not None and tuple(layer.translate[-2:]) != tuple(corner):
            layer.translate = corner
            keeper_for(viewer).reveal(layer)


class SLMWidget(ReflaoWidget):
    """Edit and display Zernike coefficients (Noll, radians) on both SLM halves.

    The editor and the layers ``SLM: excitation phase`` and ``SLM: detection phase`` follow
    what the SLM shows (the microscope's record: also a correction applied elsewhere, or a
    script's ``rig.microscope.display``): the phase over the pupil, wrapped to ``[0, 2 pi)``,
    with a cyclic colormap. Edits not yet displayed change the editor only (the status line
    says so), never the layers. *Apply*, *Zero* and *Load* are one step each
    (:meth:`Rig.step <napari_reflao.rig.Rig.step>`): the Correction widget's *Revert* undoes them.
    """

    layer_names = ("SLM: excitation phase", "SLM: detection phase")
    bounds = None
    """The gate before the SLM (:class:`~napari_reflao.correction.CorrectionBounds`; ``None``:
    :data:`~napari_reflao.correction.DEFAULT_BOUNDS`): *Apply* refuses what is beyond it, with
    the SLM as it was. Set another on the widget for a rig that needs it."""

    def _build(self) -> None:
        n = self.rig.n_modes
        self._spins: dict[tuple[int, int], FloatSpinBox] = {}
        header = row(Label(value="excitation (rad)"), Label(value="detection (rad)"))
        header.label = "mode"
        rows = [header]
        for j in range(2, n + 1):
            pair = []
            for half in (0, 1):
                spin = FloatSpinBox(value=0.0, min=-COEFFICIENT_RANGE_RAD,
                                    max=COEFFICIENT_RANGE_RAD, step=0.1)
                spin.native.setDecimals(3)
                spin.native.setKeyboardTracking(False)
                spin.changed.connect(self._edited)
                self._spins[(half, j)] = spin
                pair.append(spin)
            rows.append(row(*pair))
            rows[-1].label, rows[-1].tooltip = mode_name(j, short=True), mode_name(j)
        self.editor = Container(widgets=rows, scrollable=True)
        """The coefficient editor: Noll Z2..ZJ, excitation and detection (radians)."""
        self.editor.margins = (0, 0, 4, 0)
        self.editor.root_native_widget.setMinimumHeight(220)
        self.add(self.editor, stretch=1)
        self.apply_button, self.zero_button, self.read_button = self.buttons(
            ("Apply", self.apply), ("Zero", self.zero), ("Read back", self.read_back))
        self.read_button.tooltip = "fit the coefficients to the frame the SLM holds"
        self.params = self.form(SLM_PARAMS, "slm")
        self.add(self.params)
        self.save_button, self.load_button, _ = self.file_buttons(
            self.params, "coefficients", self.save, self.load)
        self.status = status_label()
        self.add(self.status)

        self.connect_signal(self.rig.slm_changed, self._on_slm)
        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self._on_slm(self.rig.exc_rad, self.rig.det_rad)
        self._refresh()

    def _slm_status(self) -> str:
        scope = self.rig.microscope
        if scope is None:
            return f"editing only (no microscope: {self.rig.problem})"
        return f"SLM {scope.slm}"

    # ------------------------------------------------------------------ editor
    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """The editor's (exc, det) coefficients, ``(J,)`` radians each (piston 0)."""
        n = self.rig.n_modes
        out = np.zeros((2, n))
        for (half, j), spin in self._spins.items():
            out[half, j - 1] = spin.value
        return out[0], out[1]

    def set_coefficients(self, exc_rad: Any, det_rad: Any) -> None:
        """Fill the editor (does not display; see :meth:`apply`)."""
        n = self.rig.n_modes
        for half, c in ((0, exc_rad), (1, det_rad)):
            v = np.clip(coefficient_vector(c, n, HALF_NAMES[half]), -COEFFICIENT_RANGE_RAD,
                        COEFFICIENT_RANGE_RAD)
            for j in range(2, n + 1):
                spin = self._spins[(half, j)]
                with spin.changed.blocked():
                    spin.value = float(v[j - 1])

    def _edited(self) -> None:
        if self.params.apply_on_edit.value:
            self.apply()
        elif self.rig.microscope is not None:
            self.status.setText("edited, <b>not displayed</b>: <b>Apply</b> shows it (the "
                                "layers show what the SLM shows)")

    def _show_layers(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        show_phase_pair(self.viewer, self.layer_names, exc_rad, det_rad)

    # ------------------------------------------------------------------ actions
    def apply(self, step: str = "SLM: Apply") -> None:
        """Display the editor's coefficients (worker thread; waits for the SLM to settle).

        One step named ``step`` (the Correction widget's *Revert* undoes it). While a display
        is in flight, a new request is queued (the latest edit wins), so that *apply on edit*
        keeps up with a spin box held down.
        """
        if self.runner.is_busy:
            self._pending = True
            return
        self._pending = False
        exc, det = self.coefficients()
        rig = self.rig
        if not self._passes_gate(exc, det, step):
            return

        def done(_: Any) -> None:
            self.status.setText(f"displayed ({step.removeprefix('SLM: ')})")
            self._after_display()

        self.run_task("Displaying the SLM pattern", lambda task: rig.display(exc, det, step=step),
                      status=self.status, slm_step=True, on_done=done,
                      after_failure=self._display_failed)

    def _passes_gate(self, exc: np.ndarray, det: np.ndarray, step: str) -> bool:
        """Check ``(exc, det)`` against the gate before the SLM; say why not (and show the SLM).

        Returns ``False`` (nothing displayed, the editor back to what the SLM shows) when the
        pattern is beyond :attr:`bounds`.
        """
        from napari_reflao.correction import DEFAULT_BOUNDS, check_correction
        from napari_reflao.correction._gate import ImplausibleCorrectionError

        scope = self.rig.microscope
        try:
            check_correction(exc, det, bounds=self.bounds or DEFAULT_BOUNDS,
                             layout=None if scope is None else scope.layout,
                             cause="the editor or the loaded file holds it (coefficients are "
                                   "radians of phase)")
        except ImplausibleCorrectionError as e:
            from napari_reflao._widgets._tasks import show_failure

            show_failure(step, e)
            self.status.setText("<b>not displayed</b>: beyond the gate before the SLM")
            self._display_failed()
            return False
        return True

    def _display_failed(self) -> None:
        """The editor shows what the SLM shows again (the record), dropping queued edits."""
        self._pending = False
        self._on_slm(self.rig.exc_rad, self.rig.det_rad)

    _pending = False

    def _after_display(self) -> None:
        if self._pending:
            from qtpy.QtCore import QTimer

            QTimer.singleShot(0, self.apply)  # once the runner is idle

    def zero(self) -> None:
        """Flat SLM on both halves (one step)."""
        n = self.rig.n_modes
        self.set_coefficients(np.zeros(n), np.zeros(n))
        if self.rig.microscope is not None:
            self.apply("SLM: Zero")

    def read_back(self) -> None:
        """Fit the coefficients to the frame the SLM holds (worker thread)."""
        rig = self.rig
        self.run_task("Reading the SLM frame", lambda task: rig.read_back(), status=self.status,
                      on_done=lambda _: self.status.setText("read back from the SLM frame"))

    def save(self, path: str | Path) -> Path:
        """Save the editor's coefficients as an SLM pattern (``.npy`` or ``.json``, radians)."""
        p = save_coefficients(path, *self.coefficients(), content="pattern")
        self.status.setText(f"saved {p.name}")
        return p

    def load(self, path: str | Path, *, apply: bool = True) -> None:
        """Load an SLM pattern into the editor and (by default) display it.

        Refused, with the editor and the SLM as they were (``ValueError``): a prediction (an
        estimated aberration, whose correction is its negation: the Correction widget loads it
        and *Apply* displays that), and a coefficient beyond the editor's
        :data:`COEFFICIENT_RANGE_RAD` (it would be clipped). Displaying goes through the gate
        before the SLM (:meth:`apply`).
        """
        f = read_coefficients(path)
        name = Path(path).name
        if f.content != "pattern":
            raise ValueError(f"{name} holds a prediction (an estimated aberration), not an SLM "
                             "pattern: load it in the Correction widget, whose Apply displays "
                             "its correction")
        exc, det = f.exc_rad, f.det_rad
        n = self.rig.n_modes
        for half, c in (("excitation", exc), ("detection", det)):
            big = np.flatnonzero(np.abs(c[1:n]) > COEFFICIENT_RANGE_RAD)
            if big.size:
                j = int(big[0]) + 2
                raise ValueError(
                    f"{name}: the {half} Z{j} is {c[j - 1]:g} rad, beyond the editor's "
                    f"+/-{COEFFICIENT_RANGE_RAD:g} rad: not loaded (nothing clipped); "
                    "coefficients are radians of phase, check the file's units")
        if max(exc.size, det.size) > n:
            from napari.utils.notifications import show_warning

            show_warning(f"{name}: modes beyond Z{n} were dropped")
        self.set_coefficients(exc, det)
        self.status.setText(f"loaded {name}" + (
            "" if self.rig.microscope is not None else " (editing only: no microscope)"))
        if apply and self.rig.microscope is not None:
            self.apply(f"SLM: Load {name}")

    # ------------------------------------------------------------------ state
    @gui_slot
    def _on_slm(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        self._show_layers(exc_rad, det_rad)  # what is displayed, whatever the editor holds
        if self._pending:  # newer edits are on their way to the SLM: keep them
            return
        self.set_coefficients(exc_rad, det_rad)

    @gui_slot
    def _refresh(self) -> None:
        scope = self.rig.microscope
        for b in (self.apply_button, self.read_button):
            b.enabled = scope is not None and not self.runner.is_busy
            b.tooltip = None if scope is not None else (
                "load a config in the Microscope widget first (the editor works without one)")
        self.read_button.tooltip = self.read_button.tooltip or (
            "fit the coefficients to the frame the SLM holds")
        self.status.setText(self._slm_status())

    def _on_busy(self, busy: bool) -> None:
        ok = self.rig.microscope is not None
        for b in (self.apply_button, self.read_button, self.zero_button):
            b.enabled = not busy and (ok or b is self.zero_button)
