"""The microscope's system correction: the rig's own excitation correction beneath every pattern.

A part of :class:`~napari_reflao.acquisition.Microscope` (Qt-free): :meth:`use_rig` /
:meth:`set_system_correction` set what the excitation half shows beneath every pattern the
microscope draws, :meth:`exc_shown` says what the light meets for a record.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from napari_reflao.slm import coefficient_vector


class _SystemCorrection:
    """The system correction beneath the excitation record (mixed into ``Microscope``)."""

    _system: np.ndarray
    _shown: tuple[np.ndarray, np.ndarray]

    def frame(self, exc_rad: Any, det_rad: Any) -> np.ndarray:  # the microscope's
        raise NotImplementedError

    def _show(self, frame: np.ndarray) -> None:  # the microscope's
        raise NotImplementedError

    def _record(self, exc: np.ndarray, det: np.ndarray) -> None:  # the microscope's
        raise NotImplementedError

    def _own_step(self, name: str) -> Any:  # the steps'
        raise NotImplementedError

    def _beneath(self, exc_rad: Any) -> Any:
        """``exc_rad`` with the system correction beneath it (what the excitation half shows)."""
        system = self._system
        if not system.any():
            return exc_rad
        if exc_rad is None:
            return system.copy()
        e = coefficient_vector(exc_rad, max(np.size(exc_rad), system.size), "exc_rad")
        e[: system.size] += system
        return e

    @property
    def system_exc_rad(self) -> np.ndarray:
        """The system correction beneath every excitation pattern: ``(J,)`` radians, a copy.

        The rig's own excitation aberration cancelled at the SLM (a
        :class:`~napari_reflao.optics.RigProfile`'s ``system_correction_rad``, shown by
        :meth:`use_rig`). Every frame this microscope draws -- :meth:`display`,
        :meth:`acquire`, the MDA engine, a search's probes -- shows ``exc + system`` on the
        excitation half; :attr:`exc_rad` and everything computed from stacks speak of the
        pattern *above* it. Zeros until set.
        """
        return self._system.copy()

    def exc_shown(self, exc_rad: Any = None) -> np.ndarray:
        """What the excitation half shows for the record ``exc_rad``: ``exc + system``, radians.

        ``(J,)`` Noll coefficients (``None``: a flat pattern, the system correction alone);
        the truth of a simulated focus, or anything that models the light, is of this.
        """
        shown = self._beneath(exc_rad)
        n = max(np.size(shown) if shown is not None else 0, self._system.size)
        return coefficient_vector(shown, n, "exc_rad")

    def set_system_correction(self, exc_rad: Any) -> None:
        """Show ``exc_rad`` (``(J,)`` radians, ``None`` for none) beneath every excitation pattern.

        One step (undo takes it back): the SLM shows the current record again over the new
        system correction at once.

        Raises
        ------
        ValueError
            For coefficients that are not a finite 1-D vector, or a pattern the SLM cannot
            show faithfully; the SLM and the system correction stay as they were.
        """
        if exc_rad is not None and np.size(exc_rad) == 0:
            exc_rad = None  # a profile without an excitation static aberration: none
        n = max(self._shown[0].size, np.size(exc_rad) if exc_rad is not None else 0)
        system = coefficient_vector(exc_rad, n, "system correction (exc_rad)")
        before = self._system
        with self._own_step("system correction"):
            self._system = system
            try:
                self._show(self.frame(*self._shown))
            except BaseException:
                self._system = before
                raise
            self._record(*self._shown)

    def use_rig(self, profile: Any) -> None:
        """Cancel this rig's own excitation aberration: show its profile's system correction.

        ``profile`` is a :class:`~napari_reflao.optics.RigProfile` (``reflao calibrate rig``
        measures the excitation's static aberration with the two-photon search); its
        ``system_correction_rad`` is shown beneath every excitation pattern from now on
        (:meth:`set_system_correction`). A profile without an excitation static aberration
        shows none.
        """
        self.set_system_correction(profile.system_correction_rad)
