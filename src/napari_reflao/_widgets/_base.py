"""The shape every napari-reflao dock widget shares (pymmcore-widgets' pattern)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from qtpy.QtCore import QEvent
from qtpy.QtWidgets import QLineEdit, QVBoxLayout, QWidget

from napari_reflao._widgets._common import button, connect_core, default_core, hbox, path_row
from napari_reflao._widgets._docking import follow_dock
from napari_reflao._widgets._micromanager import keep_roles_announced
from napari_reflao._widgets._tasks import TaskRunner, show_failure
from napari_reflao.rig import rig_for

if TYPE_CHECKING:
    from collections.abc import Callable

    import napari
    from qtpy.QtWidgets import QHBoxLayout

__all__ = ["GUI_WAIT_S", "ReflaoWidget", "ResumableWidget"]

GUI_WAIT_S = 2.0
"""How long a control on the GUI thread waits for the devices (:meth:`Rig.hold
<napari_reflao.rig.Rig.hold>`) before it says they are busy, rather than freezing the GUI
behind a correction or calibration that holds them."""


class ReflaoWidget(QWidget):  # type: ignore[misc]
    """A dock widget on a pymmcore-plus core, with one background task at a time.

    Subclasses lay out their controls in :meth:`_build` (called once the core, the rig, the
    task runner and the layout :attr:`box` exist) and do not override ``__init__``.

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
    **options
        The widget's own options, passed to its :meth:`_build` (e.g. the Microscope widget's
        ``config``).
    """

    def __init__(
        self,
        napari_viewer: napari.viewer.Viewer | None = None,
        *,
        mmcore: Any = None,
        parent: QWidget | None = None,
        **options: Any,
    ) -> None:
        super().__init__(parent)  # type: ignore[arg-type]  # PyQt6 6.12 stubs: parent: Self
        self.viewer = napari_viewer
        self.core = mmcore if mmcore is not None else default_core()
        self.rig = rig_for(self.core)
        keep_roles_announced(self.core)  # for napari-micromanager's exposure box on this core
        self.runner = TaskRunner(self, busy_changed=self._on_busy)
        self.box = QVBoxLayout(self)
        """The widget's vertical layout."""
        self.box.setContentsMargins(6, 6, 6, 6)
        self._build(**options)

    def _build(self) -> None:
        """Create the controls, add them to :attr:`box` and connect the signals."""

    def event(self, e: QEvent | None) -> bool:
        """Qt's event handler; put into a dock, the widget joins its siblings' tabs there.

        See :mod:`napari_reflao._widgets._docking` (napari docks a widget opened from the
        Plugins menu below the others, never in tabs).
        """
        if e is not None and e.type() == QEvent.Type.ParentChange:
            follow_dock(self)
        return bool(super().event(e))

    def connect_signal(self, signal: Any, slot: Any) -> None:
        """Connect a core or rig signal to a method of this widget until it is destroyed."""
        connect_core(self, signal, slot)

    @staticmethod
    def guarded(what: str, fn: Callable[..., Any], *args: Any) -> bool:
        """Call ``fn(*args)`` on the GUI thread; a failure becomes a notification.

        Returns
        -------
        bool
            ``True`` when ``fn`` returned, ``False`` when it raised (``"<what> failed: ..."``
            was shown).
        """
        try:
            fn(*args)
        except Exception as e:
            show_failure(what, e)
            return False
        return True

    def on_devices(
        self, what: str, fn: Callable[[], Any], restore: Callable[[], Any] | None = None
    ) -> None:
        """Run a short device call for a control on the GUI thread, holding the rig's lock.

        It waits at most :data:`GUI_WAIT_S` for a task holding the devices; a failure (also
        that wait running out) becomes a notification ``"<what> failed: ..."``, and
        ``restore()`` then shows the device's value in the control again.
        """

        def held() -> None:
            with self.rig.hold(GUI_WAIT_S):
                fn()

        if not self.guarded(what, held) and restore is not None:
            restore()

    def with_file(
        self, what: str, fn: Callable[[str], Any], title: str, file_filter: str, *,
        save_as: str | None = None,
    ) -> None:
        """Ask for a file to open (or, with ``save_as``, to save as) and call ``fn(path)``.

        Nothing happens when the dialog is cancelled; a failure of ``fn`` becomes a
        notification ``"<what> failed: ..."`` (:meth:`guarded`).
        """
        from qtpy.QtWidgets import QFileDialog

        if save_as is None:
            path, _ = QFileDialog.getOpenFileName(self, title, "", file_filter)
        else:
            path, _ = QFileDialog.getSaveFileName(self, title, save_as, file_filter)
        if path:
            self.guarded(what, fn, path)

    def _on_busy(self, busy: bool) -> None:
        """A task started (``True``) or ended: override to enable / disable controls."""


class ResumableWidget(ReflaoWidget):
    """A widget for a long job that writes into an output folder and can resume there.

    The Dataset and Training widgets: an output path that follows the form until the user
    types or chooses one (:attr:`output_edited`), and *Start* / *Resume* / *Cancel* buttons
    enabled by the task runner.
    """

    def _output_row(self, default: str, title: str) -> QHBoxLayout:
        """The output path box (:attr:`output`) with its "…" button."""
        self.output = QLineEdit(default)
        self.output_edited = False
        """The user typed or chose the output path: it no longer follows the form."""
        self.output.textEdited.connect(self._output_chosen)
        return path_row(self.output, title, on_chosen=self._output_chosen)

    def _output_chosen(self, _path: str) -> None:
        self.output_edited = True

    def _run_buttons(self, start: str, run: Callable[..., Any], resume_tooltip: str) -> QHBoxLayout:
        """:attr:`start_button`, :attr:`resume_button` and :attr:`cancel_button` in a row.

        They call ``run(resume=False)``, ``run(resume=True)`` and cancel the running task.
        """
        self.start_button = button(start, lambda: run(resume=False))
        self.resume_button = button("Resume", lambda: run(resume=True), resume_tooltip)
        self.cancel_button = button("Cancel", self.runner.cancel)
        self.cancel_button.setEnabled(False)
        return hbox(self.start_button, self.resume_button, self.cancel_button)

    def _on_busy(self, busy: bool) -> None:
        self.start_button.setEnabled(not busy)
        self.resume_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)
