"""The shape every napari-reflao dock widget shares (pymmcore-widgets' pattern).

A Qt widget (it docks and tabs, :mod:`~napari_reflao._widgets._docking`) around one magicgui
``Container`` (:attr:`ReflaoWidget.gui`) that holds the widget's forms, buttons and progress
bars, and the Qt views magicgui has no widget for (plots, tables, status lines).
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any

from magicgui.widgets import Container
from qtpy.QtCore import QEvent
from qtpy.QtWidgets import QSizePolicy, QVBoxLayout, QWidget

from napari_reflao._widgets._common import connect_core, default_core
from napari_reflao._widgets._docking import follow_dock
from napari_reflao._widgets._form import Form, align_labels, button, reset_progress, row
from napari_reflao._widgets._micromanager import keep_roles_announced
from napari_reflao._widgets._tasks import TaskRunner, describe_error, show_failure
from napari_reflao.rig import rig_for

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable
    from pathlib import Path

    import napari
    from magicgui.widgets import ProgressBar, PushButton
    from magicgui.widgets.bases import ValueWidget, Widget
    from qtpy.QtWidgets import QLabel

    from napari_reflao._forms import Param
    from napari_reflao._widgets._tasks import Task

__all__ = ["GUI_WAIT_S", "ReflaoWidget", "ResumableWidget", "calibration_folder"]

GUI_WAIT_S = 2.0
"""How long a control on the GUI thread waits for the devices (:meth:`Rig.hold
<napari_reflao.rig.Rig.hold>`) before it says they are busy, rather than freezing the GUI
behind a correction or calibration that holds them."""


def calibration_folder() -> Path:
    """Where the widgets keep each config's SLM calibration and correspondence matrix.

    ``napari_reflao.calibration`` in magicgui's user cache folder, beside the remembered form
    values (``~/.cache/magicgui`` on Linux; see :class:`~napari_reflao.rig.Rig`).
    """
    from pathlib import Path

    from magicgui._util import user_cache_dir

    return Path(user_cache_dir()) / "napari_reflao.calibration"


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
        if self.rig.calibration_dir is None:  # the GUI keeps each config's calibration
            self.rig.calibration_dir = calibration_folder()
        keep_roles_announced(self.core)  # for napari-micromanager's exposure box on this core
        self.runner = TaskRunner(self, busy_changed=self._on_busy)
        self.gui: Container[Widget] = Container(labels=False)
        """The magicgui Container every part of the widget goes into (:meth:`add`)."""
        self.gui.margins = (0, 0, 0, 0)
        # the dock's height (napari tops a widget of Preferred height with a stretch)
        self.gui.native.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Expanding)
        self._scrolled: list[Container[Any]] = []
        self.forms: list[Form] = []
        """The widget's forms (:meth:`form`), reset together by :meth:`reset_defaults`."""
        self.box = QVBoxLayout(self)
        self.box.setContentsMargins(6, 6, 6, 6)
        self.box.addWidget(self.gui.native)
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

    def showEvent(self, e: Any) -> None:
        """Qt's show event: the fields lined up in the style's font (:func:`align_labels`)."""
        for container in (self.gui, *self._scrolled):
            align_labels(container)
        super().showEvent(e)

    def connect_signal(self, signal: Any, slot: Any) -> None:
        """Connect a core or rig signal to a method of this widget until it is destroyed."""
        connect_core(self, signal, slot)

    @staticmethod
    def guarded(what: str, fn: Callable[..., Any], *args: Any) -> bool:
        """Call ``fn(*args)``; ``False`` when it raised (shown as ``"<what> failed: ..."``)."""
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

    def bind(self, widget: ValueWidget[Any], what: str, write: Callable[[Any], Any],
             read: Callable[[], Any]) -> ValueWidget[Any]:
        """A control of device state: a change is ``write(value)`` (:meth:`on_devices`).

        A failure shows ``read()`` again; nothing is remembered (the device owns the state).
        """

        def changed(value: Any) -> None:
            self.on_devices(f"{what} = {value!r}", lambda: write(value),
                            lambda: self.show_value(widget, read()))

        widget.changed.connect(changed)
        return widget

    @staticmethod
    def show_value(widget: ValueWidget[Any], value: Any) -> None:
        """Show a device's value in its control (:meth:`bind`) without writing it back."""
        with widget.changed.blocked(), contextlib.suppress(ValueError, TypeError):
            widget.value = value

    def add(self, *parts: Widget | QWidget, stretch: int = 0) -> None:
        """Append magicgui widgets, or Qt views (each in a magicgui slot), to :attr:`gui`.

        ``stretch``: the share of spare height the parts take (a plot: 1). A scrollable
        Container goes in with its scroll area (magicgui would insert its content only).
        """
        for part in parts:
            if isinstance(part, Container) and part.root_native_widget is not part.native:
                self._scrolled.append(part)
                part = part.root_native_widget
            if isinstance(part, QWidget):
                slot: Container[Widget] = Container(labels=False)
                slot.margins = (0, 0, 0, 0)
                slot.native.layout().addWidget(part)
                part = slot
            self.gui.append(part)
            if stretch:
                self.gui.native.layout().setStretch(len(self.gui) - 1, stretch)

    def file_buttons(self, form: Form, what: str, save: Callable[[Path], Any],
                     load: Callable[[Path], Any]) -> list[PushButton]:
        """*Save*, *Load* and *Defaults*: ``save`` / ``load`` the path of ``form``'s ``file``."""

        def run(verb: str, fn: Callable[[Path], Any]) -> None:
            path = form.values()["file"]
            if path is None:
                show_failure(f"{verb} {what}", ValueError("choose a file first (File, …)"))
            else:
                self.guarded(f"{verb} {what}", fn, path)

        return self.buttons(("Save", lambda: run("Saving", save)),
                            ("Load", lambda: run("Loading", load)), reset=True)

    def form(self, params: Iterable[Param], key: str) -> Form:
        """A magicgui form of ``params``, remembered between sessions under ``key``."""
        f = Form(params, key)
        self.forms.append(f)
        return f

    def reset_defaults(self) -> None:
        """Every form of the widget back to its defaults."""
        for f in self.forms:
            f.reset()

    def buttons(self, *labelled: tuple[str, Callable[[], Any]] | PushButton,
                reset: bool = False) -> list[PushButton]:
        """A row of buttons (``(text, slot)`` pairs or buttons), with *Defaults* if ``reset``."""
        made = [button(*b) if isinstance(b, tuple) else b for b in labelled]
        if reset:
            self.defaults_button = button(
                "Defaults", self.reset_defaults,
                "reset the form to its defaults (its values are remembered between sessions)")
            """Resets the forms (:meth:`reset_defaults`)."""
            made.append(self.defaults_button)
        self.add(row(*made))
        return made

    def _on_busy(self, busy: bool) -> None:
        """A task started (``True``) or ended: override to enable / disable controls."""

    def run_task(
        self,
        name: str,
        body: Callable[[Task], Any],
        *,
        status: QLabel | None = None,
        working: str = "",
        bar: ProgressBar | None = None,
        slm_step: bool = False,
        on_done: Callable[[Any], Any] | None = None,
        on_progress: Callable[[Any], None] | None = None,
        after_failure: Callable[[], None] | None = None,
    ) -> bool:
        """Start a task whose status line and progress bar end saying what became of it.

        ``status`` reads ``working`` while it runs; after a failure ``"<name> failed: <cause>"``
        (also a notification), after a cancel ``"<name> cancelled"`` (``slm_step``: the task
        was one :meth:`Rig.step <napari_reflao.rig.Rig.step>`, so both add that the SLM shows
        again what it showed before); ``bar`` then goes back to idle (after a success it keeps
        what it reached).
        ``on_done(result)`` writes the status of a success (a generator function: in steps,
        one per event-loop turn, :class:`~napari_reflao._widgets._tasks.TaskRunner`);
        ``after_failure()`` runs after a failure or a cancel. False when another task runs.
        """
        import html

        restored = "; the SLM shows what it showed before" if slm_step else ""

        def failed(exc: BaseException) -> None:
            show_failure(name, exc)
            if status is not None:
                status.setText(f"<b>{html.escape(name)} failed</b>{restored}: "
                               f"{html.escape(describe_error(exc))}")
            ended_badly()

        def cancelled() -> None:
            if status is not None:
                status.setText(f"<b>{html.escape(name)} cancelled</b>{restored}.")
            ended_badly()

        def ended_badly() -> None:
            if bar is not None:
                reset_progress(bar)
            if after_failure is not None:
                after_failure()

        started = self.runner.start(name, body, on_progress=on_progress, on_done=on_done,
                                    on_error=failed, on_cancelled=cancelled)
        if started and status is not None and working:
            status.setText(working)
        return started


class ResumableWidget(ReflaoWidget):
    """A widget for a long job that writes into an output folder and can resume there.

    The Dataset and Training widgets: a form :attr:`params` whose output path
    (:attr:`output_field`) follows the rest of the form until the user types or chooses
    another (:meth:`set_output`), and *Start* / *Resume* / *Cancel* buttons.
    """

    output_field = "out"
    """The name of the output path in :attr:`params`."""
    params: Form
    _followed = ""

    def set_output(self, path: object) -> None:
        """Show the output path that follows the form, unless the user typed or chose one."""
        if self.params.text(self.output_field) in ("", self._followed):
            self.params.set(self.output_field, path)
            self._followed = self.params.text(self.output_field)

    def reset_defaults(self) -> None:
        """The form's defaults; the output path follows the form again."""
        super().reset_defaults()
        self._default_output()

    def _default_output(self, *_: Any) -> None:
        """Show the output path that follows the form (:meth:`set_output`)."""

    def _run_buttons(self, start: str, run: Callable[..., Any], resume_tooltip: str) -> None:
        """:attr:`start_button`, :attr:`resume_button`, :attr:`cancel_button` (and *Defaults*).

        They call ``run(resume=False)``, ``run(resume=True)`` and cancel the running task.
        """
        self.start_button, self.resume_button, self.cancel_button, _ = self.buttons(
            (start, lambda: run(resume=False)),
            button("Resume", lambda: run(resume=True), resume_tooltip),
            ("Cancel", self.runner.cancel), reset=True,
        )
        self.cancel_button.enabled = False

    def _on_busy(self, busy: bool) -> None:
        self.start_button.enabled = not busy
        self.resume_button.enabled = not busy
        self.cancel_button.enabled = busy
