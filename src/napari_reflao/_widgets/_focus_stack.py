"""Focus stack: snap or stream the three camera planes into image layers; exposure."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
from qtpy.QtWidgets import (
    QCheckBox,
    QPushButton,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    button,
    float_box,
    form,
    gui_slot,
    hbox,
    int_box,
    place,
    show_image,
    status_label,
)

if TYPE_CHECKING:
    import napari

__all__ = ["FocusStackWidget", "plane_names"]

_GAP_PX = 8


def plane_names(n_planes: int) -> list[str]:
    """Layer names of the stack planes (before / at / behind focus for three planes)."""
    if n_planes == 3:
        return ["focus stack: before focus", "focus stack: at focus", "focus stack: behind focus"]
    return [f"focus stack: plane {k}" for k in range(n_planes)]


def show_stack(viewer: napari.viewer.Viewer | None, stack: np.ndarray) -> list[Any]:
    """Put a ``(P, M, M)`` stack into one image layer per plane, side by side, in place."""
    m = stack.shape[-1]
    # gamma 0.5 on display only: the defocused planes are ~10x dimmer than the in-focus peak
    return [
        show_image(
            viewer, name, plane, colormap="gray", contrast_limits=(0, 255), gamma=0.5,
            translate=place("stack", 0, k * (m + _GAP_PX)),
        )
        for k, (name, plane) in enumerate(zip(plane_names(len(stack)), stack, strict=True))
    ]


class FocusStackWidget(ReflaoWidget):
    """Snap the focus stack, or stream it live, into image layers updated in place.

    One layer per camera plane (before, at and behind focus), placed side by side. Exposure
    sets every stack camera at once; with the simulated bench, *auto exposure* scales each
    stack so its brightest pixel reads 240 counts (the bench's ``ExposureMode``).
    """

    def _build(self) -> None:
        self.snap_button = button("Snap", self.snap)
        self.live_button = QPushButton("Live")
        self.live_button.setCheckable(True)
        self.live_button.toggled.connect(self._toggle_live)
        self.exposure = float_box(0.001, 10000.0, 0.001, decimals=3, suffix=" ms", tracking=False)
        self.exposure.valueChanged.connect(self._set_exposure)
        self.auto_exposure = QCheckBox("auto (brightest pixel at 240 counts)")
        self.auto_exposure.toggled.connect(self._set_auto)
        self.interval = int_box(0, 5000, 50, suffix=" ms", tooltip="pause between live frames")
        self._live = {"interval_s": 0.05}  # read by the live worker (no Qt calls off-thread)
        self.interval.valueChanged.connect(
            lambda v: self._live.__setitem__("interval_s", v / 1e3)
        )

        self.status = status_label()
        self.last_stack: np.ndarray | None = None
        lay = self.box
        lay.addLayout(hbox(self.snap_button, self.live_button))
        lay.addLayout(form(
            ("Exposure", self.exposure),
            ("", self.auto_exposure),
            ("Live interval", self.interval),
        ))
        lay.addWidget(self.status)
        lay.addStretch(1)

        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self.connect_signal(self.core.events.exposureChanged, self._on_exposure)
        self.connect_signal(self.core.events.propertyChanged, self._on_property)
        self._refresh()

    # ------------------------------------------------------------------ state
    @gui_slot
    def _refresh(self) -> None:
        scope = self.rig.microscope
        ok = scope is not None
        for w in (self.snap_button, self.live_button, self.exposure):
            w.setEnabled(ok and not (self.runner.is_busy and w is not self.live_button))
        bench = scope.bench if scope is not None else None
        self.auto_exposure.setVisible(bench is not None)
        if scope is None:
            self.status.setText(f"no microscope: {self.rig.problem}")
            return
        self.exposure.blockSignals(True)
        try:
            self.exposure.setValue(float(self.core.getExposure(scope.cameras[0])))
        except Exception:  # a camera that cannot tell its exposure
            pass
        self.exposure.blockSignals(False)
        if bench is not None:
            self.auto_exposure.blockSignals(True)
            self.auto_exposure.setChecked(self.core.getProperty(bench, "ExposureMode") == "Auto")
            self.auto_exposure.blockSignals(False)
        if not self.status.text() or self.status.text().startswith("no microscope"):
            self.status.setText(f"cameras: {', '.join(scope.cameras)}")

    @gui_slot
    def _on_exposure(self, camera: str, value: float) -> None:
        scope = self.rig.microscope
        if scope is not None and camera == scope.cameras[0]:
            self.exposure.blockSignals(True)
            self.exposure.setValue(float(value))
            self.exposure.blockSignals(False)

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is not None and device == scope.bench and prop == "ExposureMode":
            self.auto_exposure.blockSignals(True)
            self.auto_exposure.setChecked(value == "Auto")
            self.auto_exposure.blockSignals(False)

    def _set_exposure(self, value: float) -> None:
        scope = self.rig.microscope
        if scope is None:
            return

        def write() -> None:
            for cam in scope.cameras:
                self.core.setExposure(cam, float(value))

        self.on_devices("Setting the exposure", write, self._refresh)

    def _set_auto(self, on: bool) -> None:
        scope = self.rig.microscope
        bench = scope.bench if scope is not None else None
        if bench is None:
            return

        mode = "Auto" if on else "Manual"
        self.on_devices("Setting the exposure mode",
                        lambda: self.core.setProperty(bench, "ExposureMode", mode), self._refresh)

    def _on_busy(self, busy: bool) -> None:
        self.snap_button.setEnabled(not busy and self.rig.microscope is not None)
        if not busy and self.live_button.isChecked():
            self.live_button.blockSignals(True)
            self.live_button.setChecked(False)
            self.live_button.blockSignals(False)

    # ------------------------------------------------------------------ acquisition
    def snap(self) -> None:
        """Snap one stack (worker thread) into the plane layers."""
        rig = self.rig
        self.runner.start("Snap", lambda task: rig.snap_stack(), on_done=self._show)

    def _toggle_live(self, on: bool) -> None:
        if on:
            self.start_live()
        else:
            self.stop_live()

    def start_live(self) -> None:
        """Stream stacks into the layers until :meth:`stop_live` (or the widget closes)."""
        rig = self.rig
        settings = self._live

        def live(task: Any) -> Any:
            n, t0 = 0, time.perf_counter()
            while True:
                stack = rig.snap_stack()
                n += 1
                yield stack, n / max(time.perf_counter() - t0, 1e-9)
                time.sleep(settings["interval_s"])

        if not self.live_button.isChecked():
            self.live_button.blockSignals(True)
            self.live_button.setChecked(True)
            self.live_button.blockSignals(False)
        self.runner.start("Live view", live, on_progress=self._show_live)

    def stop_live(self) -> None:
        """Stop streaming (after the frame in flight)."""
        if self.runner.task_name == "Live view":
            self.runner.cancel()

    def _show_live(self, item: tuple[np.ndarray, float]) -> None:
        stack, rate = item
        self._show(stack, f"live: {rate:.1f} stacks/s")

    def _show(self, stack: np.ndarray, prefix: str = "snapped") -> None:
        self.last_stack = stack
        show_stack(self.viewer, stack)
        peak = int(stack.max())
        saturated = float(np.mean(stack >= 255)) * 100
        self.status.setText(
            f"{prefix}: {stack.shape[0]} \u00d7 {stack.shape[1]} \u00d7 {stack.shape[2]} px, peak "
            f"{peak} counts" + (f", <b>{saturated:.2f} % saturated</b>" if saturated else "")
        )
