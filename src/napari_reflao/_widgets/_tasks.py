"""Long work off the GUI thread: napari ``thread_worker`` s that cancel cleanly and report errors.

A widget owns one :class:`TaskRunner`; ``runner.start(name, body, ...)`` runs ``body(task)`` on a
napari :class:`~napari.qt.threading.GeneratorWorker`. ``body`` is either

- a generator function: each value it yields goes to ``on_progress`` on the GUI thread, and a
  cancel request stops it right after that yield (the generator is closed *in the worker
  thread*, so its ``finally`` blocks run there: a dataset's chunk in flight is completed, a
  training run's prefetch thread is joined); or
- a plain function that calls ``task.report(value)`` for progress and ``task.check()`` where it
  may stop (used to wrap blocking library calls through a callback).

The outcome comes back through ``on_done(result)``, ``on_cancelled()`` or ``on_error(exc)``
(``on_done`` may be a generator function: each of its steps runs in an event-loop turn of its
own, so that showing a result of many layers -- each new napari layer costs the GUI thread
0.1-0.5 s, the first one more -- never holds the event loop for the whole of it; the task
counts as busy until the last step)
(default: a napari error notification ``"<name> failed: <cause>"``). An expected error (bad
input, a device or file problem: :func:`is_expected`) is one line, on the terminal too; any
other exception is a bug, logged with its traceback and a request to report it. The worker
never raises into superqt (which treats a ``RuntimeError`` from a worker as a deleted object and
drops it): every exception is caught and handed to ``on_error``.

Cancelling: ``runner.cancel()`` (a Cancel button), napari's own task manager (closing the viewer
cancels busy tasks through ``worker.quit``, which we route to the same stop flag), and the
widget's destruction (which also waits for the worker to end).
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from napari.qt.threading import GeneratorWorker, create_worker
from napari.utils.notifications import show_error
from qtpy.QtCore import QObject, QTimer, Signal  # type: ignore[attr-defined]

if TYPE_CHECKING:
    from collections.abc import Callable, Generator

__all__ = [
    "BUG_REPORTS",
    "Task",
    "TaskCancelled",
    "TaskRunner",
    "describe_error",
    "failure_text",
    "is_expected",
    "log_failure",
    "show_failure",
]

logger = logging.getLogger(__name__)

BUG_REPORTS = "https://github.com/napari-reflao/napari-reflao/issues"
"""Where a bug (an unexpected exception) is to be reported."""


class TaskCancelled(Exception):
    """Raised by :meth:`Task.check` once a cancel was requested."""


def describe_error(exc: BaseException) -> str:
    """``"Type: message"`` plus the chained causes that add information."""
    parts = [f"{type(exc).__name__}: {exc}"]
    seen = {str(exc)}
    cause = exc.__cause__ or exc.__context__
    while cause is not None and len(parts) < 4:
        text = str(cause)
        if text and text not in seen and not any(text in p for p in parts):
            parts.append(f"caused by {type(cause).__name__}: {text}")
            seen.add(text)
        cause = cause.__cause__ or cause.__context__
    return "; ".join(parts)


def is_expected(exc: BaseException) -> bool:
    """Whether ``exc`` is an expected failure rather than a bug.

    Expected: what a user can fix from the message -- bad input or settings (``ValueError``,
    and its kin: a config, store, model or phase-step error, a dark frame), files
    (``OSError``), devices (a camera, the devices busy, a timeout).
    """
    from napari_reflao.acquisition import CameraError
    from napari_reflao.rig import DevicesBusyError

    return isinstance(exc, (ValueError, OSError, CameraError, DevicesBusyError, TimeoutError))


def log_failure(what: str, exc: BaseException) -> None:
    """Log a failure: one line when expected (:func:`is_expected`), else with its traceback."""
    if is_expected(exc):
        logger.warning("%s failed: %s", what, describe_error(exc))
    else:
        logger.error("%s failed (a bug; please report it at %s)", what, BUG_REPORTS,
                     exc_info=exc)


def failure_text(what: str, exc: BaseException) -> str:
    """``"<what> failed: <cause>"``; for a bug, where to report it."""
    text = f"{what} failed: {describe_error(exc)}"
    if not is_expected(exc):
        text += (f" (this is a bug in napari-reflao: please report it at {BUG_REPORTS} with "
                 "the traceback from the terminal)")
    return text


def show_failure(what: str, exc: BaseException) -> None:
    """A napari error notification ``"<what> failed: <cause>"`` (the one wording of failures).

    Logged by :func:`log_failure`: an expected error without a traceback, a bug with one.
    """
    log_failure(what, exc)
    show_error(failure_text(what, exc))


class Task:
    """Handed to a task body: its stop flag and a progress channel to the GUI thread."""

    def __init__(self, name: str, relay: _Relay) -> None:
        self.name = name
        self.stop = threading.Event()
        self.done = threading.Event()
        self._relay = relay

    def check(self) -> None:
        """Raise :class:`TaskCancelled` if a cancel was requested."""
        if self.stop.is_set():
            raise TaskCancelled(self.name)

    def report(self, value: Any) -> None:
        """Send a progress value to ``on_progress`` (GUI thread); any thread may call it."""
        with contextlib.suppress(RuntimeError):  # the runner was deleted meanwhile
            self._relay.progress.emit(value)


@dataclass
class _Outcome:
    result: Any = None
    error: BaseException | None = None
    cancelled: bool = False


def _drive(body: Callable[[Task], Any], task: Task) -> Generator[Any, None, _Outcome]:
    """The worker's generator: runs ``body``, turns every ending into an :class:`_Outcome`."""
    try:
        out = body(task)
        if not inspect.isgenerator(out):
            return _Outcome(result=out)
        with contextlib.closing(out):
            while True:
                try:
                    item = next(out)
                except StopIteration as stop:
                    return _Outcome(result=stop.value)
                yield item
                task.check()
    except TaskCancelled:
        return _Outcome(cancelled=True)
    except Exception as e:
        return _Outcome(error=e)
    finally:
        task.done.set()


class _TaskWorker(GeneratorWorker):  # type: ignore[misc]
    """napari's generator worker whose ``quit`` asks the task to stop at its next step.

    The stock ``quit`` abandons the generator suspended at a yield (its cleanup then runs
    whenever it is garbage-collected, in any thread); ours lets it finish in its own thread.
    """

    task: Task | None = None

    def quit(self) -> None:
        if self.task is not None:
            self.task.stop.set()
        else:  # pragma: no cover - always set before start
            super().quit()


class _Relay(QObject):  # type: ignore[misc]
    progress = Signal(object)


class TaskRunner(QObject):  # type: ignore[misc]
    """Runs one task at a time for a widget.

    Parameters
    ----------
    parent
        The widget; its destruction cancels the task and waits for the worker to end.
    busy_changed
        Called with ``True`` / ``False`` when a task starts / ends (enable buttons).
    """

    busy = Signal(bool)

    def __init__(self, parent: QObject, busy_changed: Callable[[bool], None] | None = None) -> None:
        super().__init__(parent)  # type: ignore[arg-type]  # PyQt6 6.12 stubs: parent: Self
        self._relay = _Relay(self)  # type: ignore[arg-type]
        self._relay.progress.connect(self._on_report)
        self._task: Task | None = None
        self._worker: _TaskWorker | None = None
        self._handlers: dict[str, Any] = {}
        self._steps: tuple[str, Generator[Any, Any, Any]] | None = None
        self._step_timer = QTimer(self)  # a child: it dies with the runner, steps and all
        self._step_timer.setSingleShot(True)
        self._step_timer.setInterval(0)
        self._step_timer.timeout.connect(self._next_step)
        if busy_changed is not None:
            self.busy.connect(busy_changed)
        # a free function holding no reference to the widget: runs while it is destroyed
        self._refs: list[Task] = []
        parent.destroyed.connect(_make_shutdown(self._refs))

    @property
    def is_busy(self) -> bool:
        """True while a task runs."""
        return self._task is not None

    @property
    def task_name(self) -> str:
        """The running task's name ("" when idle)."""
        return self._task.name if self._task is not None else ""

    def start(
        self,
        name: str,
        body: Callable[[Task], Any],
        *,
        on_progress: Callable[[Any], None] | None = None,
        on_done: Callable[[Any], Any] | None = None,
        on_cancelled: Callable[[], None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
        on_finally: Callable[[], None] | None = None,
    ) -> bool:
        """Start ``body(task)`` on a worker thread; False (and a notification) if one runs."""
        if self._task is not None:
            show_error(f"{name}: wait until '{self._task.name}' has finished (or cancel it)")
            return False
        task = Task(name, self._relay)
        worker = create_worker(_drive, body, task, _worker_class=_TaskWorker, _start_thread=False)
        worker.task = task
        self._handlers = {
            "progress": on_progress, "done": on_done, "cancelled": on_cancelled,
            "error": on_error, "finally": on_finally,
        }
        worker.yielded.connect(self._on_report)
        worker.returned.connect(self._on_returned)
        self._task, self._worker = task, worker
        self._refs[:] = [task]
        self.busy.emit(True)
        worker.start()
        return True

    def cancel(self) -> None:
        """Ask the running task to stop at its next step (no-op when idle)."""
        if self._task is not None:
            self._task.stop.set()

    def _on_report(self, value: Any) -> None:
        handler = self._handlers.get("progress")
        if handler is not None and self._task is not None:
            handler(value)

    def _on_returned(self, outcome: _Outcome) -> None:
        task, handlers = self._task, self._handlers
        self._worker = None
        name = task.name if task is not None else "task"
        steps: Any = None
        try:
            if outcome.error is not None:
                if handlers.get("error") is not None:
                    handlers["error"](outcome.error)
                else:
                    show_failure(name, outcome.error)
            elif outcome.cancelled:
                if handlers.get("cancelled") is not None:
                    handlers["cancelled"]()
            elif handlers.get("done") is not None:
                steps = handlers["done"](outcome.result)
        except Exception as e:  # a GUI update failed: say so rather than lose it
            self._update_failed(name, e)
        if inspect.isgenerator(steps):  # the rest in event-loop turns of their own
            self._steps = (name, steps)
            self._step_timer.start()
        else:
            self._finish()

    def _next_step(self) -> None:
        if self._steps is None:  # pragma: no cover - finished meanwhile
            return
        name, steps = self._steps
        try:
            next(steps)
        except StopIteration:
            self._finish()
            return
        except Exception as e:
            self._update_failed(name, e)
            self._finish()
            return
        self._step_timer.start()

    @staticmethod
    def _update_failed(name: str, e: BaseException) -> None:
        logger.exception("updating the widget after %s failed", name, exc_info=e)
        show_error(f"{name}: updating the display failed: {describe_error(e)}")

    def _finish(self) -> None:
        handlers = self._handlers
        self._task, self._handlers, self._steps = None, {}, None
        try:
            if handlers.get("finally") is not None:
                handlers["finally"]()
        finally:
            self.busy.emit(False)


def _make_shutdown(refs: list[Task]) -> Callable[..., None]:
    def shutdown(*_: Any) -> None:
        for task in list(refs):
            task.stop.set()
            task.done.wait(30.0)

    return shutdown
