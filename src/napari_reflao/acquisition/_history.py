"""What the SLM showed before each step: the microscope's undo history (Qt-free).

A *step* is one action of a user or a script (a display, a correction, a calibration): the
:class:`SLMState` before it is kept, so that a failure or a cancel inside restores it and
:meth:`Microscope.undo <napari_reflao.acquisition.Microscope.undo>` goes back one step.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["HISTORY_STEPS", "SLMHistory", "SLMState", "SLMStep"]

HISTORY_STEPS = 32
"""Steps an undo can go back (each keeps one SLM frame, 2.2 MB on the rig's 1920 x 1152 SLM)."""


@dataclass(frozen=True, eq=False)
class SLMState:
    """Everything that makes what the SLM shows: the frame, its coefficients, the calibration.

    Attributes
    ----------
    frame
        The uint8 frame displayed, ``(height, width)`` (both halves).
    exc_rad, det_rad
        The microscope's record of it: ``(J,)`` radians per half.
    geometry
        The SLM device's calibration properties ``(name, value)`` the frame was drawn with
        (pupil centres, radii, rotation, flip, the 2 pi grey level), as the device gives them.
    system_exc_rad
        The system correction shown beneath the excitation record (``(J,)`` radians;
        ``None``: none).
    """

    frame: np.ndarray
    exc_rad: np.ndarray
    det_rad: np.ndarray
    geometry: tuple[tuple[str, str], ...]
    system_exc_rad: np.ndarray | None = None

    def same_as(self, other: SLMState) -> bool:
        """Whether ``other`` shows exactly this (the same pixels, record and calibration)."""
        return (self.geometry == other.geometry
                and _same_system(self.system_exc_rad, other.system_exc_rad)
                and np.array_equal(self.exc_rad, other.exc_rad)
                and np.array_equal(self.det_rad, other.det_rad)
                and np.array_equal(self.frame, other.frame))


def _same_system(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Two system corrections are the same (``None`` is all zeros)."""
    za = a is None or not np.any(a)
    zb = b is None or not np.any(b)
    if za or zb:
        return za and zb
    assert a is not None and b is not None
    return a.shape == b.shape and bool(np.array_equal(a, b))


@dataclass(frozen=True)
class SLMStep:
    """One step of the history: its name and what the SLM showed before it."""

    name: str
    before: SLMState


class SLMHistory:
    """The last :data:`HISTORY_STEPS` steps, newest last; safe to use from several threads."""

    def __init__(self, steps: int = HISTORY_STEPS) -> None:
        self._steps: deque[SLMStep] = deque(maxlen=int(steps))
        self._lock = threading.Lock()

    def push(self, step: SLMStep) -> None:
        """Add a step (the oldest goes once there are :data:`HISTORY_STEPS`)."""
        with self._lock:
            self._steps.append(step)

    def pop(self) -> SLMStep | None:
        """Take the newest step off (``None`` when there is none)."""
        with self._lock:
            return self._steps.pop() if self._steps else None

    def clear(self) -> None:
        """Forget every step."""
        with self._lock:
            self._steps.clear()

    @property
    def names(self) -> tuple[str, ...]:
        """The steps' names, oldest first."""
        with self._lock:
            return tuple(s.name for s in self._steps)
