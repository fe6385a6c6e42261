"""The microscope's steps: what one action displayed, undone whole by a failure or by undo.

A part of :class:`~napari_reflao.acquisition.Microscope` (Qt-free): :meth:`transaction` makes a
block one step, :meth:`undo` goes back one, :meth:`state` / :meth:`restore` read and show again
everything the SLM shows (the frame, the record, the calibration). The history itself is
:class:`~napari_reflao.acquisition._history.SLMHistory`.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.acquisition._history import SLMHistory, SLMState, SLMStep
from napari_reflao.devices import GEOMETRY_PROPERTIES

if TYPE_CHECKING:
    from collections.abc import Iterator


class _Steps:
    """Steps with undo over a microscope's SLM (mixed into ``Microscope``)."""

    core: Any
    slm: str
    history_changed: Any
    _frame: np.ndarray | None
    _shown: tuple[np.ndarray, np.ndarray]
    _system: np.ndarray  # the system correction beneath the excitation record
    _steps: Any  # threading.local: depth of open transactions and display hooks
    _history: SLMHistory

    def frame(self, exc_rad: Any, det_rad: Any) -> np.ndarray:  # the microscope's
        raise NotImplementedError

    def _show(self, frame: np.ndarray) -> None:  # the microscope's
        raise NotImplementedError

    def _record(self, exc: np.ndarray, det: np.ndarray) -> None:  # the microscope's
        raise NotImplementedError

    def state(self) -> SLMState:
        """What the SLM shows now: frame, record and calibration (:class:`SLMState`)."""
        frame = self._frame
        if frame is None:  # shown behind the record's back (an MDA's odd frame): ask the SLM
            try:
                frame = np.array(self.core.getSLMImage(self.slm), dtype=np.uint8, copy=True)
            except Exception:
                frame = self.frame(*self._shown)
        exc, det = self._shown
        return SLMState(frame, exc.copy(), det.copy(), self._geometry(), self._system.copy())

    def _geometry(self) -> tuple[tuple[str, str], ...]:
        core, slm = self.core, self.slm
        return tuple((name, str(core.getProperty(slm, name)))
                     for name in GEOMETRY_PROPERTIES if core.hasProperty(slm, name))

    def restore(self, state: SLMState) -> None:
        """Show ``state`` again exactly: its calibration, its frame, its record.

        Not a step (:meth:`undo` and a failed :meth:`transaction` use it); nothing is shown
        when the SLM shows ``state`` already.
        """
        if self.state().same_as(state):
            return
        core, slm = self.core, self.slm
        hooks = getattr(self._steps, "hooks", None)
        self._steps.hooks = []  # a watcher that cancels the step must not cancel its undoing
        try:
            for name, value in state.geometry:
                if str(core.getProperty(slm, name)) != value:
                    core.setProperty(slm, name, value)
            self._show(state.frame)
        finally:
            self._steps.hooks = hooks if hooks is not None else []
        system = state.system_exc_rad
        self._system = np.zeros_like(self._system) if system is None else system.copy()
        self._record(state.exc_rad.copy(), state.det_rad.copy())

    def _depth(self) -> int:
        return int(getattr(self._steps, "depth", 0))

    @contextlib.contextmanager
    def transaction(self, name: str) -> Iterator[SLMState]:
        """One step: what the block displays is undone whole by :meth:`undo`, or by a failure.

        Parameters
        ----------
        name
            What the step is (``"Correct (hybrid)"``), for :attr:`history`.

        Yields
        ------
        SLMState
            What the SLM showed before the step.

        Notes
        -----
        Any exception in the block (a failure, a cancel, ``KeyboardInterrupt``) shows again
        what the SLM showed before the block (:meth:`restore`) and propagates; should that
        fail too, the exception carries a note saying so. A transaction inside another (in
        the same thread) is part of the outer step; its failure restores what the SLM showed
        at its own start. A block that changes nothing adds no step.
        """
        depth = self._depth()
        before = self.state()
        self._steps.depth = depth + 1
        try:
            yield before
        except BaseException as e:
            self._restore_after(before, e)
            raise
        finally:
            self._steps.depth = depth
        if depth == 0:
            self._push(name, before)

    @contextlib.contextmanager
    def _own_step(self, name: str) -> Iterator[None]:
        """A :meth:`transaction` when no step is open in this thread, else part of it."""
        if self._depth():
            yield
        else:
            with self.transaction(name):
                yield

    def _restore_after(self, before: SLMState, error: BaseException) -> None:
        try:
            self.restore(before)
        except Exception as e:
            error.add_note(
                f"the SLM could not be shown again as it was before ({type(e).__name__}: {e}): "
                "check the SLM, then display a known pattern (SLM widget: Zero)")

    def _push(self, name: str, before: SLMState) -> None:
        if not self.state().same_as(before):
            self._history.push(SLMStep(name, before))
            self.history_changed.emit()

    @property
    def history(self) -> tuple[str, ...]:
        """The steps :meth:`undo` can go back, oldest first (their names)."""
        return self._history.names

    def undo(self) -> str | None:
        """Show what the SLM showed before the last step; its name (``None``: no step left).

        A failure to show it (the SLM refuses the frame) propagates; the step then stays in
        :attr:`history`.
        """
        step = self._history.pop()
        if step is None:
            return None
        try:
            self.restore(step.before)
        except Exception:
            self._history.push(step)
            raise
        self.history_changed.emit()
        return step.name
