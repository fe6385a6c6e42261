"""pymmcore-widgets on the same core (napari-micromanager's toolbar) see what our loads did.

napari-micromanager's own *Load* leaves its toolbar showing the file it loaded. Two of its
widgets cannot learn a load made elsewhere from the core's events (and the exposure box does
not even learn its own), so napari-reflao tells them:

- pymmcore-widgets' ``ConfigurationWidget`` (the config box) follows no core event: it shows
  what its own *Load* loaded, or its placeholder ``MMConfig_demo.cfg``
  (:func:`show_in_config_boxes`).
- ``DefaultCameraExposureWidget`` (the exposure box) tracks the camera that
  ``propertyChanged("Core", "Camera", label)`` names. UniMMCore announces a Python camera as
  ``""`` (the C++ core's view), and with Qt signals those announcements arrive through the
  event loop after the load: each one is answered, once it has been delivered, with the real
  label (:func:`keep_roles_announced`, :func:`napari_reflao.devices.announce_current_devices`),
  so that the box follows ``CamFocus`` instead of greying out, whoever loaded the config.
"""

from __future__ import annotations

import functools
import weakref
from typing import TYPE_CHECKING, Any

from qtpy.QtCore import QTimer
from superqt.utils import ensure_main_thread

from napari_reflao.devices import DEVICE_ROLES, announce_current_devices

if TYPE_CHECKING:
    from pathlib import Path

__all__ = ["keep_roles_announced", "show_in_config_boxes"]

_ATTR = "_napari_reflao_roles_announced"


def show_in_config_boxes(core: Any, path: str | Path) -> int:
    """Show ``path`` in every pymmcore-widgets config box on ``core``; how many there were."""
    try:
        from pymmcore_widgets import ConfigurationWidget
    except ImportError:  # no pymmcore-widgets, no such box
        return 0
    from qtpy.QtWidgets import QApplication

    boxes = [w for w in QApplication.allWidgets()
             if isinstance(w, ConfigurationWidget) and getattr(w, "_mmc", None) is core]
    for box in boxes:
        box.cfg_LineEdit.setText(str(path))
    return len(boxes)


def keep_roles_announced(core: Any) -> None:
    """Answer each ``propertyChanged("Core", <role>, "")`` that hides a Python device.

    Installed once per core (the first napari-reflao widget on it does), for the core's
    lifetime; the devices current now are announced as well.
    """
    if getattr(core, _ATTR, False) or not hasattr(core, "isPyDevice"):
        return
    setattr(core, _ATTR, True)
    ref = weakref.ref(core)
    core.events.propertyChanged.connect(functools.partial(_on_core_property, ref))
    _announce_later(ref, DEVICE_ROLES)


def _on_core_property(ref: weakref.ref[Any], device: str, prop: str, value: Any) -> None:
    if device == "Core" and prop in DEVICE_ROLES and not value:
        _announce_later(ref, (prop,))


@ensure_main_thread  # type: ignore[misc]
def _announce_later(ref: weakref.ref[Any], roles: tuple[str, ...]) -> None:
    # after the emission being delivered: its later receivers would otherwise get "" last
    QTimer.singleShot(0, functools.partial(_announce, ref, roles))


def _announce(ref: weakref.ref[Any], roles: tuple[str, ...]) -> None:
    core = ref()
    if core is not None:
        announce_current_devices(core, roles)
