"""The shape every napari-reflao dock widget shares (pymmcore-widgets' pattern)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from qtpy.QtWidgets import QVBoxLayout, QWidget

from napari_reflao._widgets._common import connect_core, default_core
from napari_reflao._widgets._rig import rig_for
from napari_reflao._widgets._tasks import TaskRunner

if TYPE_CHECKING:
    import napari

__all__ = ["ReflaoWidget"]


class ReflaoWidget(QWidget):  # type: ignore[misc]
    """A dock widget on a pymmcore-plus core, with one background task at a time.

    Parameters
    ----------
    napari_viewer
        The viewer whose layers the widget updates (napari passes it); ``None`` for a widget
        without layers (tests, scripts).
    mmcore
        The core (default: the shared ``CMMCorePlus.instance()``, created as a ``UniMMCore``),
        so the widgets work beside napari-micromanager on the same core.
    parent
        Qt parent.
    """

    def __init__(
        self,
        napari_viewer: napari.viewer.Viewer | None = None,
        *,
        mmcore: Any = None,
        parent: QWidget | None = None,
    ) -> None:
        super().__init__(parent)  # type: ignore[arg-type]  # PyQt6 6.12 stubs: parent: Self
        self.viewer = napari_viewer
        self.core = mmcore if mmcore is not None else default_core()
        self.rig = rig_for(self.core)
        self.runner = TaskRunner(self, busy_changed=self._on_busy)
        self.box = QVBoxLayout(self)
        """The widget's vertical layout."""
        self.box.setContentsMargins(6, 6, 6, 6)

    def connect_signal(self, signal: Any, slot: Any) -> None:
        """Connect a core or rig signal to a method of this widget until it is destroyed."""
        connect_core(self, signal, slot)

    def _on_busy(self, busy: bool) -> None:
        """A task started (``True``) or ended: override to enable / disable controls."""
