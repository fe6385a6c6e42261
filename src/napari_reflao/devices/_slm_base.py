"""The SLM device shape shared by the simulated and the real SLM (template method).

:class:`ReflaoSLM` is a UniMMCore :class:`~pymmcore_plus.experimental.unicore.SLMDevice`: the
core calls ``set_image`` / ``display_image`` (Micro-Manager's ``setSLMImage`` /
``displaySLMImage``); the base validates the frame, skips re-displaying the frame already
shown, starts the liquid-crystal settle clock and hands the pixels to one small vendor hook,
:meth:`ReflaoSLM._write_frame` (the simulated SLM passes them to its bench, the Meadowlark SLM
to the Blink SDK) -- the shape of slmsuite's ``SLM.set_phase`` / ``_set_phase_hw``.

The frame is 1152 x 1920 uint8 (rows, columns): the left half (columns 0..959) carries the
excitation pattern, the right half the detection pattern. Per half, properties describe the
*calibration* an acquisition draws with (:class:`napari_reflao.slm.SLMGeometry`): pupil centre
x / y and radius (pixels of the half window), rotation (degrees), flip along x and the grey level
that gives 2 pi. ``busy()`` is True until the displayed pattern has settled (``SettleTime_ms``),
so ``core.waitForDevice(slm)`` waits for the liquid crystal; the read-only
``SettleRemaining_ms`` says how long is left (``waitForDevice`` polls only every 10 ms, so an
acquisition sleeps that long first).

Property setters emit ``core.events.propertyChanged`` themselves: pymmcore-plus 0.18.1 does not
emit it for Python devices.

Frames through the core: UniMMCore 0.18.1's ``setSLMImage`` casts the caller's array with
``np.asarray(pixels, dtype=<the device's dtype>)`` *before* ``set_image`` sees it (a float frame
of 300.7 arrives as 44, a uint16 1000 as 232), and ``setSLMPixelsTo`` fills with
``np.full(shape, level, dtype=uint8)``; the device only holds a proxy of the core, so it cannot
change that call. What it can see: the core enters the device (``with slm:``) between receiving
the argument and casting it. :meth:`ReflaoSLM.__enter__` reads the original argument from that
caller (``setSLMImage`` / ``setSLMPixelsTo`` of pymmcore-plus, local ``args``) and refuses a bad
frame (:func:`napari_reflao.slm.check_frame`) or grey level
(:func:`napari_reflao.slm.check_grey_level`) before anything is cast or loaded. Should a later
pymmcore-plus rename those, the check is skipped there (``tests/test_bad_input.py`` fails then),
and ``set_image`` still checks what it receives.
"""

from __future__ import annotations

import math
import sys
import time
from abc import abstractmethod
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from pymmcore_plus.experimental.unicore import SLMDevice

from napari_reflao._util import check_float
from napari_reflao.slm import SLMGeometry, SLMLayout, check_frame, check_grey_level

if TYPE_CHECKING:
    from collections.abc import Callable
    from types import FrameType
    from typing import Self

    from numpy.typing import DTypeLike

__all__ = ["GEOMETRY_PROPERTIES", "ReflaoSLM"]

# property suffix -> (SLMGeometry field, type, limits)
_GEOMETRY_FIELDS: dict[str, tuple[str, type, tuple[float, float]]] = {
    "CentreX_px": ("centre_x_px", float, (-10000.0, 10000.0)),
    "CentreY_px": ("centre_y_px", float, (-10000.0, 10000.0)),
    "Radius_px": ("radius_px", float, (8.0, 10000.0)),
    "Rotation_deg": ("rotation_deg", float, (-360.0, 360.0)),
    "FlipX": ("flip_x", int, (0, 1)),
    "Grey2Pi": ("grey_2pi", int, (1, 256)),
}
_HALF_PREFIX = {"exc": "Exc", "det": "Det"}

GEOMETRY_PROPERTIES: dict[str, tuple[str, str]] = {
    f"{_HALF_PREFIX[half]}{suffix}": (half, fld)
    for half in ("exc", "det")
    for suffix, (fld, _, _) in _GEOMETRY_FIELDS.items()
}
"""SLM property name -> (half, :class:`SLMGeometry` field), e.g. ``"ExcCentreX_px"``."""


class ReflaoSLM(SLMDevice):
    """Base of napari-reflao's SLM devices: two pupil halves, settle time, template method.

    Subclasses implement :meth:`_write_frame` (send a validated uint8 frame to the device).
    """

    WIDTH_PX = 1920
    HEIGHT_PX = 1152

    def __init__(self) -> None:
        super().__init__()
        layout = SLMLayout(width_px=self.WIDTH_PX, height_px=self.HEIGHT_PX)
        self._geometry: dict[str, SLMGeometry] = {"exc": layout.exc, "det": layout.det}
        self._settle_ms = 10.0
        self._exposure_ms = 0.0
        self._loaded: np.ndarray | None = None
        self._displayed: np.ndarray | None = None
        self._display_s = -math.inf
        for name, (half, fld) in GEOMETRY_PROPERTIES.items():
            _, typ, limits = _GEOMETRY_FIELDS[name[3:]]
            self.register_property(
                name,
                default_value=typ(getattr(self._geometry[half], fld)),
                getter=_geometry_getter(half, fld, typ),
                setter=_geometry_setter(name, half, fld, typ),
                limits=limits,
                property_type=typ,
            )
        self.register_property(
            "SettleTime_ms",
            default_value=self._settle_ms,
            getter=attr_getter("_settle_ms"),
            setter=method_setter("_set_settle_ms"),
            limits=(0.0, 10000.0),
            property_type=float,
        )
        self.register_property(
            "SettleRemaining_ms",
            default_value=0.0,
            getter=method_getter("settle_remaining_ms"),
            is_read_only=True,
            property_type=float,
        )

    def __enter__(self) -> Self:
        """Lock the device, as every core call does; first refuse a bad frame the core would cast.

        Raises
        ------
        ValueError
            When the core's ``setSLMImage`` / ``setSLMPixelsTo`` was given a frame or grey level
            this SLM cannot show as is (see the module docstring); the device is not locked.
        """
        self._check_core_argument(sys._getframe(1))
        return super().__enter__()

    def _check_core_argument(self, caller: FrameType) -> None:
        name = caller.f_code.co_name
        if name not in ("setSLMImage", "setSLMPixelsTo"):
            return
        if not str(caller.f_globals.get("__name__", "")).startswith("pymmcore_plus."):
            return
        args = caller.f_locals.get("args")
        if not isinstance(args, tuple) or not args:
            return
        if name == "setSLMImage":  # args: (pixels,), the label already taken off
            check_frame(args[-1], self.shape())
        else:  # args: ([label,] level) or ([label,] red, green, blue)
            for level in args[1:] if len(args) in (2, 4) else args:
                check_grey_level(level)

    # ------------------------------------------------------------------ helpers
    def _emit(self, name: str, value: Any) -> None:
        """Tell the core's listeners that property ``name`` changed (0.18.1 does not)."""
        try:
            core = self.core
        except AttributeError:  # not loaded into a core
            return
        core.events.propertyChanged.emit(self.get_label(), name, str(value))

    def _set_settle_ms(self, value: Any) -> None:
        v = check_float(value, "SettleTime_ms", ge=0)
        self._settle_ms = v
        self._settle_changed(v)
        self._emit("SettleTime_ms", v)

    def _settle_changed(self, settle_ms: float) -> None:
        """Hook: the settle time changed (milliseconds)."""

    @property
    def layout(self) -> SLMLayout:
        """The calibration an acquisition draws with (size and both halves' geometry)."""
        return SLMLayout(
            width_px=self.WIDTH_PX,
            height_px=self.HEIGHT_PX,
            exc=self._geometry["exc"],
            det=self._geometry["det"],
        )

    @property
    def settle_ms(self) -> float:
        """Liquid-crystal response time, milliseconds."""
        return self._settle_ms

    def settle_remaining_ms(self, now_s: float | None = None) -> float:
        """Milliseconds until the displayed pattern has settled (0 when settled)."""
        now = time.perf_counter() if now_s is None else now_s
        return max(0.0, self._settle_ms - (now - self._display_s) * 1e3)

    # ------------------------------------------------------------------ SLMDevice API
    def shape(self) -> tuple[int, int]:
        """Frame shape ``(rows, cols)`` = (1152, 1920); the core reads width as ``shape()[1]``."""
        return (self.HEIGHT_PX, self.WIDTH_PX)

    def dtype(self) -> DTypeLike:
        """uint8 grey levels."""
        return np.uint8

    def set_image(self, pixels: np.ndarray) -> None:
        """Load a frame (uint8, 1152 x 1920); it shows after :meth:`display_image`.

        Raises
        ------
        ValueError
            For a frame :func:`napari_reflao.slm.check_frame` refuses (not uint8 grey levels or
            integers 0..255, or the wrong shape).
        """
        f = check_frame(pixels, self.shape()).copy()
        f.setflags(write=False)  # a private, read-only copy: the bench may keep it as is
        self._loaded = f

    def get_image(self) -> np.ndarray:
        """The frame loaded last (what ``displaySLMImage`` shows), or the displayed one."""
        if self._loaded is not None:
            return self._loaded
        if self._displayed is not None:
            return self._displayed
        return np.zeros(self.shape(), dtype=np.uint8)

    def display_image(self) -> None:
        """Show the loaded frame; the liquid crystal then settles for ``SettleTime_ms``.

        Showing the frame already displayed is a no-op (no new settle window).
        """
        if self._loaded is None:
            raise RuntimeError(
                f"SLM {self.get_label()!r}: no image loaded; call setSLMImage before "
                "displaySLMImage"
            )
        frame = self._loaded
        if self._displayed is not None and np.array_equal(frame, self._displayed):
            return
        now = time.perf_counter()
        started = self._write_frame(frame, now)
        self._displayed = frame
        self._display_s = now if started is None else started

    def busy(self) -> bool:
        """True until the displayed pattern has settled."""
        return self.settle_remaining_ms() > 0.0

    def set_exposure(self, interval_ms: float) -> None:
        """Store the SLM exposure (ms; illumination is not switched by this device)."""
        v = check_float(interval_ms, "SLM exposure", ge=0, unit="ms")
        self._exposure_ms = v
        try:
            self.core.events.SLMExposureChanged.emit(self.get_label(), v)
        except AttributeError:
            pass

    def get_exposure(self) -> float:
        """The stored SLM exposure, milliseconds."""
        return self._exposure_ms

    # ------------------------------------------------------------------ vendor hook
    @abstractmethod
    def _write_frame(self, frame: np.ndarray, now_s: float) -> float | None:
        """Send a validated uint8 frame (rows, cols) to the device, at ``now_s`` seconds.

        Returns the ``time.perf_counter()`` second at which the liquid crystal started to
        respond (after the transfer), or ``None`` for ``now_s``.
        """


def _geometry_getter(half: str, fld: str, typ: type) -> Any:
    def get(dev: ReflaoSLM) -> Any:
        return typ(getattr(dev._geometry[half], fld))

    return get


def _geometry_setter(name: str, half: str, fld: str, typ: type) -> Any:
    def set_(dev: ReflaoSLM, value: Any) -> None:
        v: Any = float(value)
        if typ is int:
            if v != round(v):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            v = bool(round(v)) if fld == "flip_x" else round(v)
        dev._geometry[half] = replace(dev._geometry[half], **{fld: v})  # validates
        dev._emit(name, int(v) if typ is int else v)

    return set_


def attr_getter(attr: str) -> Callable[[Any], Any]:
    """A property getter reading ``device.<attr>`` (for ``register_property``)."""

    def get(dev: Any) -> Any:
        return getattr(dev, attr)

    return get


def method_setter(method: str, convert: Callable[[Any], Any] = lambda v: v) -> Any:
    """A property setter calling ``device.<method>(convert(value))``."""

    def set_(dev: Any, value: Any) -> None:
        getattr(dev, method)(convert(value))

    return set_


def method_getter(method: str) -> Callable[[Any], Any]:
    """A property getter returning ``device.<method>()``."""

    def get(dev: Any) -> Any:
        return getattr(dev, method)()

    return get
