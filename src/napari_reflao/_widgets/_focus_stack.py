"""Focus stack: snap or stream the three camera planes into image layers; exposure."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import CheckBox, FloatSpinBox

from napari_reflao._forms import Param
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import gui_slot, place, show_image, status_label

if TYPE_CHECKING:
    from collections.abc import Iterator

    import napari

__all__ = ["FocusStackWidget", "focus_stack_of", "is_focus_stack", "plane_names"]

LIVE_INTERVAL = Param("interval_ms", int, 50, label="Live interval (ms)", min=0,
                      widget={"max": 5000}, help="pause between live stacks")
"""The live view's parameter (:meth:`FocusStackWidget.start_live`)."""
_GAP_PX = 8


def is_focus_stack(layer: Any) -> bool:
    """Whether an image layer holds focus stacks: ``(..., 3, M, M)``, one channel, one scale."""
    shape: tuple[int, ...] = getattr(getattr(layer, "data", None), "shape", ())
    return (type(layer).__name__ == "Image" and not getattr(layer, "rgb", False)
            and not getattr(layer, "multiscale", False) and len(shape) >= 3
            and shape[-3] == 3 and shape[-1] == shape[-2])


def focus_stack_of(layer: Any, point: Any = None) -> np.ndarray:
    """The ``(3, M, M)`` uint8 stack of an image layer.

    A layer of several stacks (a dataset's ``(N, 3, M, M)`` images) gives the one at ``point``
    (world coordinates: the viewer's slider).
    """
    data = layer.data
    lead = data.ndim - 3
    if lead:
        where = np.zeros(lead) if point is None else np.asarray(layer.world_to_data(point))
        data = data[tuple(int(np.clip(round(float(v)), 0, n - 1))
                          for v, n in zip(where[:lead], data.shape[:lead], strict=True))]
    stack = np.asarray(data)
    if stack.dtype != np.uint8:
        raise ValueError(f"layer {layer.name!r}: a focus stack is 8-bit camera counts (uint8), "
                         f"this one is {stack.dtype}")
    return stack


def plane_names(n_planes: int) -> list[str]:
    """Layer names of the stack planes (before / at / behind focus for three planes)."""
    if n_planes == 3:
        return ["focus stack: before focus", "focus stack: at focus", "focus stack: behind focus"]
    return [f"focus stack: plane {k}" for k in range(n_planes)]


def show_stack(viewer: napari.viewer.Viewer | None, stack: np.ndarray) -> list[Any]:
    """Put a ``(P, M, M)`` stack into one image layer per plane, side by side, in place."""
    return list(show_stack_steps(viewer, stack))


def show_stack_steps(viewer: napari.viewer.Viewer | None, stack: np.ndarray) -> Iterator[Any]:
    """:func:`show_stack` a plane at a time: yields each plane's layer once it is shown."""
    m = stack.shape[-1]
    # gamma 0.5 on display only: the defocused planes are ~10x dimmer than the in-focus peak
    for k, (name, plane) in enumerate(zip(plane_names(len(stack)), stack, strict=True)):
        yield show_image(
            viewer, name, plane, colormap="gray", contrast_limits=(0, 255), gamma=0.5,
            translate=place("stack", 0, k * (m + _GAP_PX)),
        )


def saturation_note(stack: np.ndarray) -> str:
    """``", <b>12 pixels saturated (0.011 %)</b>"``, or ``""`` when none reads 255."""
    n = int(np.count_nonzero(stack >= 255))
    if not n:
        return ""
    return (f", <b>{n} pixel{'' if n == 1 else 's'} saturated "
            f"({100 * n / stack.size:.2g} %)</b>")


class FocusStackWidget(ReflaoWidget):
    """Snap the focus stack, or stream it live, into image layers updated in place.

    One layer per camera plane (before, at and behind focus), placed side by side. Exposure
    sets every stack camera at once; with the simulated bench, *auto exposure* scales each
    stack so its brightest pixel reads 240 counts (the bench's ``ExposureMode``).
    """

    def _build(self) -> None:
        self.snap_button, self.live_button, _ = self.buttons(
            ("Snap", self.snap), ("Live", lambda: None), reset=True)
        self.live_button.native.setCheckable(True)  # pressed while streaming
        self.live_button.native.toggled.connect(
            lambda on: self.start_live() if on else self.stop_live())
        # the cameras' and the bench's state, not remembered: the devices own it
        self.exposure = FloatSpinBox(value=1.0, min=0.001, max=10000.0, step=0.1,
                                     label="Exposure (ms)", gui_only=True)
        self.exposure.native.setDecimals(3)
        self.exposure.native.setKeyboardTracking(False)
        self.bind(self.exposure, "Setting the exposure", self._set_exposure, self._exposure)
        self.auto_exposure = CheckBox(text="auto (brightest pixel at 240 counts)", gui_only=True)
        self.bind(self.auto_exposure, "Setting the exposure mode", self._set_auto, self._auto)
        self.params = self.form([LIVE_INTERVAL], "focus_stack")
        self.params.insert(0, self.exposure)  # one column of fields
        self.params.insert(1, self.auto_exposure)
        self.status = status_label()
        self.last_stack: np.ndarray | None = None
        self.add(self.params, self.status)
        self.gui.native.layout().addStretch(1)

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
            w.enabled = ok and not (self.runner.is_busy and w is not self.live_button)
            w.tooltip = None if ok else "load a config in the Microscope widget first"
        bench = scope.bench if scope is not None else None
        self.auto_exposure.visible = bench is not None
        if scope is None:
            self.status.setText(f"no microscope: {self.rig.problem}")
            return
        self.show_value(self.exposure, self._exposure())
        if bench is not None:
            self.show_value(self.auto_exposure, self._auto())
            self._exposure_follows_mode(self._auto())
        if not self.status.text() or self.status.text().startswith("no microscope"):
            self.status.setText(f"cameras: {', '.join(scope.cameras)}")

    def _exposure(self) -> Any:
        scope = self.rig.microscope
        try:
            return float(self.core.getExposure(scope.cameras[0])) if scope else None
        except Exception:  # a camera that cannot tell its exposure: nothing to show
            return None

    def _auto(self) -> bool:
        scope = self.rig.microscope
        bench = scope.bench if scope is not None else None
        return bench is not None and self.core.getProperty(bench, "ExposureMode") == "Auto"

    @gui_slot
    def _on_exposure(self, camera: str, value: float) -> None:
        scope = self.rig.microscope
        if scope is not None and camera == scope.cameras[0]:
            self.show_value(self.exposure, float(value))

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is not None and device == scope.bench and prop == "ExposureMode":
            self.show_value(self.auto_exposure, value == "Auto")
            self._exposure_follows_mode(value == "Auto")

    def _exposure_follows_mode(self, auto: bool) -> None:
        """Auto exposure sets the scale itself: the Exposure field is then not editable."""
        if auto:
            self.exposure.enabled = False
            self.exposure.tooltip = "auto exposure is on: untick it to set the exposure"
        else:
            self.exposure.enabled = self.rig.microscope is not None and not self.runner.is_busy
            self.exposure.tooltip = None

    def _set_exposure(self, value: float) -> None:
        scope = self.rig.require_microscope()
        for cam in scope.cameras:
            self.core.setExposure(cam, float(value))

    def _set_auto(self, on: bool) -> None:
        bench = self.rig.require_microscope().bench
        if bench is not None:
            self.core.setProperty(bench, "ExposureMode", "Auto" if on else "Manual")

    def _on_busy(self, busy: bool) -> None:
        self.snap_button.enabled = not busy and self.rig.microscope is not None
        self._press_live(False if not busy else self.live_button.value)

    def _press_live(self, on: bool) -> None:
        """Show the live button pressed (or not) without starting or stopping anything."""
        native = self.live_button.native
        native.blockSignals(True)
        native.setChecked(on)
        native.blockSignals(False)

    # ------------------------------------------------------------------ acquisition
    def snap(self) -> None:
        """Snap one stack (worker thread) into the plane layers."""
        rig = self.rig
        self.runner.start("Snap", lambda task: rig.snap_stack(), on_done=self._show)

    def start_live(self) -> None:
        """Stream stacks into the layers until :meth:`stop_live` (or the widget closes)."""
        rig, params = self.rig, self.params
        settings = {"interval_s": params.interval_ms.value / 1e3}  # the worker reads no Qt

        def follow(ms: int) -> None:
            settings["interval_s"] = ms / 1e3

        def live(task: Any) -> Any:
            n, t0 = 0, time.perf_counter()
            while True:
                stack = rig.snap_stack()
                n += 1
                yield stack, n / max(time.perf_counter() - t0, 1e-9)
                time.sleep(settings["interval_s"])

        params.interval_ms.changed.connect(follow)
        self._press_live(True)
        def show(item: tuple[np.ndarray, float]) -> None:
            self._show(item[0], f"live: {item[1]:.1f} stacks/s")

        if not self.runner.start("Live view", live, on_progress=show,
                                 on_finally=lambda: params.interval_ms.changed.disconnect(follow)):
            params.interval_ms.changed.disconnect(follow)

    def stop_live(self) -> None:
        """Stop streaming (after the frame in flight)."""
        if self.runner.task_name == "Live view":
            self.runner.cancel()

    def _show(self, stack: np.ndarray, prefix: str = "snapped") -> None:
        self.last_stack = stack
        show_stack(self.viewer, stack)
        peak = int(stack.max())
        self.status.setText(
            f"{prefix}: {stack.shape[0]} \u00d7 {stack.shape[1]} \u00d7 {stack.shape[2]} px, peak "
            f"{peak} counts" + saturation_note(stack))
