"""What a loaded core holds, as the :class:`~napari_reflao.acquisition.Microscope` needs it.

The simulated bench, the focus-stack cameras (a list snapped in turn, or one multi-channel
camera), the two-photon detector, where the optical axis lies on each sensor, and the SLM
calibration read from the SLM's geometry properties. Plain functions of the core: the
microscope calls them once when it is built (the layout, at every pattern it draws).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pymmcore_plus import DeviceType

from napari_reflao.devices import GEOMETRY_PROPERTIES, TWO_PHOTON_ROLE
from napari_reflao.slm import SLMGeometry, SLMLayout

if TYPE_CHECKING:
    from collections.abc import Sequence


class CameraSwitch:
    """Make ``label`` the core's camera inside a ``with`` block; the previous one after it."""

    def __init__(self, core: Any, label: str) -> None:
        self.core, self.label = core, label
        self.previous = ""

    def __enter__(self) -> None:
        self.previous = self.core.getCameraDevice()
        if self.previous != self.label:
            self.core.setCameraDevice(self.label)

    def __exit__(self, *exc: object) -> None:
        if self.previous and self.core.getCameraDevice() != self.previous:
            self.core.setCameraDevice(self.previous)


def find_bench(core: Any) -> str | None:
    """Label of the simulated bench device (``SimulatedBenchDevice``), or ``None``."""
    for label in core.getLoadedDevices():
        if label != "Core" and core.getDeviceName(label) == "SimulatedBenchDevice":
            return str(label)
    return None


def find_two_photon(core: Any, two_photon: str | bool | None) -> str | None:
    """Label of the two-photon detector (see :class:`Microscope`'s ``two_photon``), or ``None``."""
    loaded = set(core.getLoadedDevicesOfType(DeviceType.Camera))
    if two_photon is False:
        return None
    if isinstance(two_photon, str):
        if two_photon not in loaded:
            raise ValueError(
                f"two_photon={two_photon!r} is not a loaded camera device "
                f"(cameras: {sorted(loaded)})"
            )
        return two_photon
    if two_photon not in (None, True):
        raise ValueError(
            f"two_photon must be a camera label, None or False, got {two_photon!r}"
        )
    marked: list[str] = sorted(c for c in loaded if core.hasProperty(c, "ReflaoRole")
                               and core.getProperty(c, "ReflaoRole") == TWO_PHOTON_ROLE)
    if len(marked) > 1:
        raise ValueError(f"several cameras say they are the two-photon detector ({marked}): "
                         "pass two_photon=<label>")
    if marked:
        return marked[0]
    if TWO_PHOTON_ROLE in loaded:  # the label convention of a real rig's config
        return TWO_PHOTON_ROLE
    if two_photon is True:
        raise ValueError(
            "no two-photon detector in this config: label it 'TwoPhoton' or pass "
            f"two_photon=<label> (cameras: {sorted(loaded)})"
        )
    return None


def find_cameras(
    core: Any, cameras: str | Sequence[str] | None
) -> tuple[tuple[str, ...], bool]:
    """The stack cameras (see :class:`Microscope`'s ``cameras``); whether one has channels."""
    loaded = set(core.getLoadedDevicesOfType(DeviceType.Camera))
    if isinstance(cameras, str):
        cameras = [cameras]
    if cameras is None:
        current = core.getCameraDevice()
        if current and core.getNumberOfCameraChannels() > 1:
            return (current,), True
        sims = [c for c in loaded if core.hasProperty(c, "FocalPlaneOffset_rad")]
        if sims:
            sims.sort(key=lambda c: float(core.getProperty(c, "FocalPlaneOffset_rad")))
            return tuple(sims), False
        if current:
            return (current,), False
        raise ValueError("the core has no camera device; pass cameras=[...]")
    labels = tuple(str(c) for c in cameras)
    for c in labels:
        if c not in loaded:
            raise ValueError(f"{c!r} is not a loaded camera device (cameras: {sorted(loaded)})")
    if len(labels) == 1:
        with CameraSwitch(core, labels[0]):
            return labels, core.getNumberOfCameraChannels() > 1
    return labels, False


def camera_axes(
    core: Any, cameras: Sequence[str], axis_px: Any
) -> dict[str, tuple[float, float]]:
    """The optical axis ``(x, y)`` on each camera, pixels (default: the centre of its ROI)."""
    out = {}
    for label in cameras:
        if isinstance(axis_px, dict):
            xy = axis_px.get(label)
        else:
            xy = axis_px
        if xy is None:
            x, y, w, h = (int(v) for v in core.getROI(label))
            xy = (x + w / 2.0, y + h / 2.0)
        out[label] = (float(xy[0]), float(xy[1]))
    return out


def slm_layout(core: Any, slm: str) -> SLMLayout:
    """The SLM calibration the patterns are drawn with, read from the SLM's properties."""
    width, height = int(core.getSLMWidth(slm)), int(core.getSLMHeight(slm))
    base = SLMLayout(width_px=width, height_px=height)
    if not core.hasProperty(slm, "ExcCentreX_px"):
        return base
    geometry: dict[str, dict[str, Any]] = {"exc": {}, "det": {}}
    for name, (half, fld) in GEOMETRY_PROPERTIES.items():
        value = core.getProperty(slm, name)
        if fld in ("flip_x",):
            value = bool(int(float(value)))
        elif fld == "grey_2pi":
            value = int(float(value))
        else:
            value = float(value)
        geometry[half][fld] = value
    return SLMLayout(
        width_px=width,
        height_px=height,
        exc=SLMGeometry(**geometry["exc"]),
        det=SLMGeometry(**geometry["det"]),
    )
