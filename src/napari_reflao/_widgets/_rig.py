"""What the widgets of one core share: the microscope, the SLM coefficients shown, one lock.

The core owns the hardware state (pymmcore-widgets' rule); a :class:`Rig` adds what a core does
not know about our instrument: the :class:`~napari_reflao.acquisition.Microscope` built on it,
the Zernike coefficients the widgets last displayed on each SLM half, and the latest dataset,
model and correspondence matrix, so that one widget's output is the next one's default. There
is one rig per core (:func:`rig_for`), kept on the core itself so that it lives exactly as long.

Widgets run long work on worker threads; the rig's lock serialises their use of the devices
(a live view and a correction never interleave a display and a snap). Signals are psygnal
signals and may be emitted from any thread: a Qt slot must hop to the GUI thread itself
(``superqt.utils.ensure_main_thread``).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from psygnal import Signal

from napari_reflao.acquisition import Microscope
from napari_reflao.devices import bench_of, load_config

if TYPE_CHECKING:
    from collections.abc import Callable

    from napari_reflao.devices import SimulatedBench

__all__ = ["DEFAULT_MODES", "NoMicroscopeError", "Rig", "RigMicroscope", "rig_for"]

DEFAULT_MODES = 28
_ATTR = "_napari_reflao_rig"


class NoMicroscopeError(ValueError):
    """The core has no napari-reflao microscope (no config with an SLM and cameras loaded)."""


def rig_for(core: Any) -> Rig:
    """The :class:`Rig` of ``core`` (created on first use, stored on the core)."""
    rig = getattr(core, _ATTR, None)
    if rig is None:
        rig = Rig(core)
        setattr(core, _ATTR, rig)
    return rig


def _vector(c: Any, n_modes: int, name: str) -> np.ndarray:
    out = np.zeros(n_modes)
    if c is None:
        return out
    a = np.asarray(c, dtype=float).ravel()
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    out[: min(n_modes, a.size)] = a[:n_modes]
    out[0] = 0.0  # piston is not a degree of freedom
    return out


class Rig:
    """Shared state of the widgets on one core.

    Attributes
    ----------
    core
        The pymmcore-plus core (a ``UniMMCore`` for the simulated devices).
    lock
        Re-entrant lock held while the devices are used (display, snap).
    last_dataset, last_model, correspondence
        The latest dataset store path, trained model path and correspondence matrix ``(J, J)``
        produced by a widget (defaults for the next one), or ``None``.
    """

    microscope_changed = Signal()
    """A config was loaded or unloaded: :attr:`microscope` changed (maybe to ``None``)."""
    slm_changed = Signal(object, object)
    """``(exc_rad, det_rad)`` now displayed (``(J,)`` radians each)."""
    dataset_ready = Signal(str)
    model_ready = Signal(str)
    correspondence_ready = Signal(object)

    def __init__(self, core: Any, n_modes: int = DEFAULT_MODES) -> None:
        self.core = core
        self.n_modes = int(n_modes)
        self.lock = threading.RLock()
        self._microscope: Microscope | None = None
        self._problem = "no config loaded"
        self.config_path: str | None = None
        self._exc = np.zeros(self.n_modes)
        self._det = np.zeros(self.n_modes)
        self.last_dataset: str | None = None
        self.last_model: str | None = None
        self.correspondence: np.ndarray | None = None
        core.events.systemConfigurationLoaded.connect(self._on_config_loaded)
        if len(core.getLoadedDevices()) > 1:  # a config was loaded before we came
            self._rebuild()

    # ------------------------------------------------------------------ microscope
    @property
    def microscope(self) -> Microscope | None:
        """The microscope on this core, or ``None`` (see :attr:`problem`)."""
        return self._microscope

    @property
    def problem(self) -> str:
        """Why there is no microscope ("" when there is one)."""
        return "" if self._microscope is not None else self._problem

    def require_microscope(self) -> Microscope:
        """The microscope, or :class:`NoMicroscopeError` saying what to do."""
        if self._microscope is None:
            raise NoMicroscopeError(
                f"no microscope ({self._problem}): load a config in the napari-reflao "
                "Microscope widget first"
            )
        return self._microscope

    def load_config(self, path: str | Path) -> Microscope:
        """Validate and load a Micro-Manager config into the core; build the microscope.

        Raises
        ------
        napari_reflao.devices.ConfigError
            ``file:line: problem`` for a config that cannot load.
        NoMicroscopeError
            The config loaded but has no SLM or no camera.
        """
        p = Path(path).expanduser().resolve()
        if not hasattr(self.core, "isPyDevice"):
            raise NoMicroscopeError(
                f"the core is a {type(self.core).__name__}, which cannot load Python devices "
                "('#py' lines); napari-reflao needs a pymmcore_plus.experimental.unicore.UniMMCore "
                "(create the widgets first, or pass mmcore=UniMMCore())"
            )
        with self.lock:
            self._microscope = None
            self.config_path = None
            try:
                load_config(self.core, p)  # emits systemConfigurationLoaded -> _rebuild
            except Exception as e:
                self._microscope = None
                self._problem = f"loading {p.name} failed"
                self.microscope_changed.emit()
                raise e
            self.config_path = str(p)
            scope = self._rebuild()
        if scope is None:
            raise NoMicroscopeError(f"{p}: {self._problem}")
        return scope

    def _on_config_loaded(self) -> None:
        self._rebuild()

    def _rebuild(self) -> Microscope | None:
        with self.lock:
            try:
                scope: Microscope | None = Microscope(self.core, n_modes=self.n_modes)
            except Exception as e:  # no SLM / camera: not an error until someone needs it
                scope = None
                self._problem = str(e)
            if scope is not None and self.config_path is not None:
                scope.config_path = self.config_path
            self._microscope = scope
            self._exc = np.zeros(self.n_modes)  # a freshly loaded SLM shows a flat frame
            self._det = np.zeros(self.n_modes)
        self.microscope_changed.emit()
        self.slm_changed.emit(self._exc.copy(), self._det.copy())
        return scope

    @property
    def bench(self) -> SimulatedBench | None:
        """The simulated bench behind the devices (ground truth), or ``None`` on a real rig."""
        scope = self._microscope
        if scope is None or scope.bench is None:
            return None
        try:
            return bench_of(self.core, scope.bench)
        except RuntimeError:
            return None

    # ------------------------------------------------------------------ SLM state
    @property
    def exc_rad(self) -> np.ndarray:
        """Excitation coefficients displayed (``(J,)``, radians; a copy)."""
        return self._exc.copy()

    @property
    def det_rad(self) -> np.ndarray:
        """Detection coefficients displayed (``(J,)``, radians; a copy)."""
        return self._det.copy()

    def display(self, exc_rad: Any, det_rad: Any) -> None:
        """Show coefficients on both halves (``None`` keeps that half) and wait until settled."""
        scope = self.require_microscope()
        with self.lock:
            exc = self._exc if exc_rad is None else _vector(exc_rad, self.n_modes, "exc_rad")
            det = self._det if det_rad is None else _vector(det_rad, self.n_modes, "det_rad")
            scope.display(exc, det)
            self._exc, self._det = exc.copy(), det.copy()
        self.slm_changed.emit(exc.copy(), det.copy())

    def read_back(self) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients fitted to the frame the SLM holds (someone else may have changed it).

        Updates the rig's state to what was read. Python SLM devices only.
        """
        from napari_reflao.slm import coefficients_from_frame

        scope = self.require_microscope()
        with self.lock:
            frame = self.core.getSLMImage(scope.slm)
            c = coefficients_from_frame(np.asarray(frame), self.n_modes, scope.layout)
            self._exc, self._det = c[0].copy(), c[1].copy()
            self._exc[0] = self._det[0] = 0.0
        self.slm_changed.emit(self._exc.copy(), self._det.copy())
        return self.exc_rad, self.det_rad

    def snap_stack(self) -> np.ndarray:
        """One focus stack ``(P, M, M)`` uint8 (under the lock)."""
        scope = self.require_microscope()
        with self.lock:
            return scope.snap_stack()


class RigMicroscope:
    """The rig's microscope as the core APIs see it, with every display going through the rig.

    ``napari_reflao.correction`` / ``calibration`` take a microscope with ``display`` and
    ``snap_stack``; this adapter keeps the rig's SLM state (and the SLM widget) in step, holds
    the rig's lock, and calls ``on_step`` after each display and snap (progress, cancellation).
    Other attributes (``core``, ``slm``, ``layout``, ``snap_stacks``...) are the microscope's.
    """

    def __init__(self, rig: Rig, on_step: Callable[[str], None] | None = None) -> None:
        self._rig = rig
        self._scope = rig.require_microscope()
        self._on_step = on_step

    def __getattr__(self, name: str) -> Any:
        return getattr(self._scope, name)

    def display(self, exc_rad: Any, det_rad: Any) -> None:
        """Display through the rig (a ``None`` half stays flat, as the Microscope does)."""
        n = self._rig.n_modes
        self._rig.display(
            np.zeros(n) if exc_rad is None else exc_rad,
            np.zeros(n) if det_rad is None else det_rad,
        )
        if self._on_step is not None:
            self._on_step("display")

    def snap_stack(self) -> np.ndarray:
        """Snap under the rig's lock."""
        stack = self._rig.snap_stack()
        if self._on_step is not None:
            self._on_step("snap")
        return stack

    def snap_stacks(self, z_offsets_um: Any) -> np.ndarray:
        """Stacks at several axial offsets, under the rig's lock."""
        with self._rig.lock:
            stacks = self._scope.snap_stacks(z_offsets_um)
        if self._on_step is not None:
            self._on_step("snap")
        return stacks
