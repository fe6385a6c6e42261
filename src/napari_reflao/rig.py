"""What the widgets of one core share: the microscope, one lock, the latest results.

The core owns the hardware state (pymmcore-widgets' rule) and the
:class:`~napari_reflao.acquisition.Microscope` is the one record of what each SLM half shows. A
:class:`Rig` adds only what neither knows: the microscope built on the core (rebuilt whenever a
config is loaded, also by napari-micromanager), one lock for the devices, and the latest
dataset, model and correspondence matrix, so that one widget's output is the next one's
default. There is one rig per core (:func:`rig_for`), kept on the core itself so that it lives
exactly as long. It is Qt-free; the widgets in ``napari_reflao._widgets`` are thin views of it.

- **What the SLM shows.** :attr:`Rig.exc_rad` / :attr:`Rig.det_rad` read the microscope's
  record, and :attr:`Rig.slm_changed` relays :attr:`Microscope.slm_changed
  <napari_reflao.acquisition.Microscope.slm_changed>` (re-connected when the microscope is
  rebuilt). The rig keeps no copy: a display through the rig, a widget, a
  :class:`~napari_reflao.correction.Corrector` or a script on ``rig.microscope`` is seen alike.
  ``None`` is a flat half everywhere, as in :meth:`Microscope.display
  <napari_reflao.acquisition.Microscope.display>`.
- **Steps and undo.** Every user action is one step (:meth:`Rig.step`: the lock and the
  microscope's :meth:`~napari_reflao.acquisition.Microscope.transaction`): a failure or a cancel
  inside shows again exactly what the SLM showed before it, and :meth:`Rig.undo` goes back one
  action (:attr:`Rig.history`, :attr:`Rig.history_changed`). A new config starts a new history.
- **The lock.** A task that uses the devices takes :attr:`Rig.lock` for its whole length (a
  correction, a centring, a correspondence measurement), so nothing else displays between its
  display and its snap; :meth:`display`, :meth:`snap_stack` and :meth:`read_back` take it per
  call. The correction and calibration functions get the microscope itself and report progress
  through their own ``progress`` hooks, which is also where a task can be cancelled. A control
  on the GUI thread uses :meth:`hold` with a short wait, so that it never freezes the GUI
  behind a long task.

- **Calibration per config.** With :attr:`Rig.calibration_dir` set (the widgets set it), the
  SLM's calibration (pupil centres, radii, rotation, flip, 2 pi grey level: its geometry
  properties) and the correspondence matrix are saved per config file whenever they change
  (:meth:`Rig.save_calibration`), and put back when that config is loaded again
  (:attr:`Rig.calibration_note` says from when and where). Scripts leave it ``None``: nothing is
  saved or restored behind their back.

- **Long acquisitions.** :class:`LockedAcquisition` is the microscope for
  ``iter_generate(backend="devices", acquisition=...)``: it takes the lock per chunk of samples,
  not for the whole run, so that a live view or an SLM edit gets the devices between chunks.

Signals are psygnal signals and may be emitted from any thread: a Qt slot must hop to the GUI
thread itself (``superqt.utils.ensure_main_thread``).
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import itertools
import json
import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from psygnal import Signal

from napari_reflao.acquisition import Microscope
from napari_reflao.devices import GEOMETRY_PROPERTIES, bench_of, load_config

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator

    from napari_reflao.devices import SimulatedBench

__all__ = [
    "DEFAULT_MODES",
    "DevicesBusyError",
    "LockedAcquisition",
    "NoMicroscopeError",
    "Rig",
    "rig_for",
]

DEFAULT_MODES = 28
_ATTR = "_napari_reflao_rig"
logger = logging.getLogger(__name__)


def calibration_file(folder: str | Path, config: str | Path) -> Path:
    """Where the calibration of the rig that ``config`` describes is kept in ``folder``.

    One JSON file per config file (its resolved path), named after it.
    """
    resolved = str(Path(config).expanduser().resolve())
    key = hashlib.sha256(resolved.encode()).hexdigest()[:12]
    return Path(folder) / f"{Path(config).stem}-{key}.json"


class NoMicroscopeError(ValueError):
    """The core has no napari-reflao microscope (no config with an SLM and cameras loaded)."""


class DevicesBusyError(RuntimeError):
    """A task holds the devices longer than the caller of :meth:`Rig.hold` would wait."""


def rig_for(core: Any) -> Rig:
    """The :class:`Rig` of ``core`` (created on first use, stored on the core)."""
    rig = getattr(core, _ATTR, None)
    if rig is None:
        rig = Rig(core)
        setattr(core, _ATTR, rig)
    return rig


class Rig:
    """Shared state of the widgets on one core.

    Parameters
    ----------
    core
        The pymmcore-plus core (a ``UniMMCore`` for the simulated devices).
    n_modes
        Zernike modes ``J`` the microscope starts with and the SLM editor shows.

    Attributes
    ----------
    lock
        Re-entrant lock held while the devices are used (see the module docstring).
    config_path
        The config file loaded through :meth:`load_config`, or ``None``.
    last_dataset, last_model, correspondence
        The latest dataset store path, trained model path and correspondence matrix ``(J, J)``
        produced by a widget (defaults for the next one), or ``None``. The matrix belongs to
        the rig: a new config replaces it (with the one saved for that config, or ``None``).
    calibration_dir
        Folder of the calibrations saved per config (:meth:`save_calibration`); ``None``
        (default): none saved, none restored.
    calibration_note
        What the last config load restored of a saved calibration ("" when nothing).
    """

    microscope_changed = Signal()
    """A config was loaded or unloaded: :attr:`microscope` changed (maybe to ``None``)."""
    slm_changed = Signal(object, object)
    """``(exc_rad, det_rad)`` now shown (``(J,)`` radians each): the microscope's signal,
    relayed; also emitted with the new record when the microscope is rebuilt."""
    history_changed = Signal()
    """A step was added to :attr:`history` or undone, or the microscope was rebuilt."""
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
        self.last_dataset: str | None = None
        self.last_model: str | None = None
        self.correspondence: np.ndarray | None = None
        self.calibration_dir: Path | None = None
        self.calibration_note = ""
        self._saved_calibration: dict[str, Any] | None = None  # as last written or read
        self._notices = itertools.count(1)  # systemConfigurationLoaded notifications, numbered
        self._last_notice = 0
        self._built_for = 0  # the last notice the current microscope accounts for
        core.events.systemConfigurationLoaded.connect(self._on_config_loaded)
        if len(core.getLoadedDevices()) > 1:  # a config was loaded before we came
            self._rebuild()

    # ------------------------------------------------------------------ microscope
    @property
    def microscope(self) -> Microscope | None:
        """The microscope on this core, or ``None`` (see :attr:`problem`).

        Also ``None`` once its devices were unloaded (``core.unloadAllDevices()`` by a script or
        napari-micromanager), before the core's late notice of it has rebuilt the rig.
        """
        scope = self._microscope
        return None if scope is None or self._unloaded(scope) else scope

    def _unloaded(self, scope: Microscope) -> bool:
        try:
            return scope.slm not in self.core.getLoadedDevices()
        except RuntimeError:  # a core being torn down
            return True

    @property
    def problem(self) -> str:
        """Why there is no microscope ("" when there is one)."""
        scope = self._microscope
        if scope is None:
            return self._problem
        return "its devices were unloaded (core.unloadAllDevices)" if self._unloaded(scope) else ""

    def require_microscope(self) -> Microscope:
        """The microscope, or :class:`NoMicroscopeError` saying what to do."""
        scope = self.microscope
        if scope is None:
            raise NoMicroscopeError(
                f"no microscope ({self.problem}): load a config in the napari-reflao "
                "Microscope widget first"
            )
        return scope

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
            self._set_microscope(None)
            self.config_path = str(p)  # for the microscope the load's notice builds
            before = self._last_notice
            try:
                load_config(self.core, p)  # emits systemConfigurationLoaded -> _rebuild
            except Exception:
                self.config_path = None
                self._problem = f"loading {p.name} failed"
                self.microscope_changed.emit()
                raise
            if self._built_for > before:  # rebuilt on the load's own notice
                scope = self._microscope
            else:
                scope = self._rebuild()
        if scope is None:
            raise NoMicroscopeError(f"{p}: {self._problem}")
        return scope

    def _on_config_loaded(self) -> None:
        # pymmcore-plus delivers this signal twice per load, once from its callback thread,
        # possibly while load_config holds the lock and waits for the same signal (psygnal
        # serialises its emissions): never wait for the lock here, rebuild once per load.
        notice = self._last_notice = next(self._notices)
        if self.lock.acquire(blocking=False):
            try:
                self._rebuild_for(notice)
            finally:
                self.lock.release()
        else:  # a load or a task holds the devices: rebuild when it lets go
            threading.Thread(target=self._rebuild_when_free, args=(notice,), daemon=True).start()

    def _rebuild_when_free(self, notice: int) -> None:
        with self.lock:
            self._rebuild_for(notice)

    def _rebuild_for(self, notice: int) -> None:
        if self._built_for < notice:  # no rebuild since this notice came
            self._rebuild()

    def _rebuild(self) -> Microscope | None:
        with self.lock:
            self._built_for = self._last_notice
            self._restore_calibration()
            try:
                scope: Microscope | None = Microscope(self.core, n_modes=self.n_modes)
            except Exception as e:  # no SLM / camera: not an error until someone needs it
                scope = None
                self._problem = str(e)
            if scope is not None and self.config_path is not None:
                scope.config_path = self.config_path
            self._set_microscope(scope)
        self.microscope_changed.emit()
        self.slm_changed.emit(self.exc_rad, self.det_rad)  # a new microscope shows a flat frame
        self.history_changed.emit()  # and has nothing to undo
        self.correspondence_ready.emit(self.correspondence)  # this rig's, or None
        return scope

    # ------------------------------------------------------------------ calibration
    def _config_file(self) -> str | None:
        path = self.config_path
        if path is None:
            with contextlib.suppress(Exception):
                path = self.core.systemConfigurationFile() or None
        return path

    def _calibration(self) -> dict[str, Any] | None:
        """The calibration the devices hold now (geometry, matrix), or ``None`` without an SLM."""
        slm = self.core.getSLMDevice()
        if not slm:
            return None
        geometry = {name: str(self.core.getProperty(slm, name)) for name in GEOMETRY_PROPERTIES
                    if self.core.hasProperty(slm, name)}
        matrix = None if self.correspondence is None else np.asarray(
            self.correspondence, float).tolist()
        return {"geometry": geometry, "correspondence": matrix}

    def save_calibration(self) -> Path | None:
        """Save the SLM's calibration and the correspondence matrix for the loaded config.

        Written to :func:`calibration_file` in :attr:`calibration_dir` when it changed since it
        was last saved or restored. ``None`` (nothing written) without a folder, a config
        file or an SLM, or when nothing changed.
        """
        config = self._config_file()
        if self.calibration_dir is None or config is None:
            return None
        now = self._calibration()
        if now is None or now == self._saved_calibration:
            return None
        path = calibration_file(self.calibration_dir, config)
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"config": str(Path(config).resolve()),
                  "saved": datetime.datetime.now().isoformat(timespec="seconds"), **now}
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=1))
        tmp.replace(path)  # never a torn file
        self._saved_calibration = now
        return path

    def set_correspondence(self, matrix: np.ndarray | None) -> None:
        """Use ``matrix`` (``(J, J)``) as this rig's correspondence matrix; saved, announced."""
        self.correspondence = None if matrix is None else np.asarray(matrix, float)
        self._autosave()
        self.correspondence_ready.emit(self.correspondence)

    def _autosave(self) -> None:
        try:
            self.save_calibration()
        except OSError as e:  # a full disk must not fail the action that changed it
            logger.warning("the calibration could not be saved: %s", e)

    def _restore_calibration(self) -> None:
        """Put back the calibration saved for the config just loaded (before the microscope)."""
        self.correspondence = None  # the old rig's
        self.calibration_note = ""
        self._saved_calibration = None
        config = self._config_file()
        slm = self.core.getSLMDevice()
        if self.calibration_dir is None or config is None or not slm:
            return
        path = calibration_file(self.calibration_dir, config)
        if not path.is_file():
            return
        try:
            record = json.loads(path.read_text())
            for name, value in record.get("geometry", {}).items():
                if name in GEOMETRY_PROPERTIES and self.core.hasProperty(slm, name):
                    self.core.setProperty(slm, name, value)
            matrix = record.get("correspondence")
            if matrix is not None:
                m = np.asarray(matrix, float)
                if m.ndim != 2 or m.shape[0] != m.shape[1] or not np.isfinite(m).all():
                    raise ValueError(f"the correspondence matrix is not square: {m.shape}")
                self.correspondence = m
        except Exception as e:  # a damaged file: say so, load the config without it
            self.calibration_note = (f"the saved calibration {path} could not be used ({e}); "
                                     "calibrate again (it is then saved anew)")
            logger.warning("%s", self.calibration_note)
            return
        self._saved_calibration = self._calibration()
        what = "pupil geometry" + (" and correspondence matrix"
                                   if self.correspondence is not None else "")
        self.calibration_note = (f"{what} restored from the calibration saved "
                                 f"{record.get('saved', '?')} ({path.name})")

    def _set_microscope(self, scope: Microscope | None) -> None:
        """Use ``scope`` from now on, relaying its signal instead of the previous one's."""
        old = self._microscope
        if old is not None:
            old.slm_changed.disconnect(self._relay_slm)
            old.history_changed.disconnect(self.history_changed.emit)
            old.history_changed.disconnect(self._autosave)
        self._microscope = scope
        if scope is not None:
            scope.slm_changed.connect(self._relay_slm)
            scope.history_changed.connect(self.history_changed.emit)
            scope.history_changed.connect(self._autosave)  # a centring, a centre typed, undo

    def _relay_slm(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        self.slm_changed.emit(exc_rad, det_rad)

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

    # ------------------------------------------------------------------ devices
    @contextlib.contextmanager
    def hold(self, wait_s: float | None = None) -> Iterator[None]:
        """Hold :attr:`lock` for a block, waiting at most ``wait_s`` seconds (``None``: no limit).

        Raises
        ------
        DevicesBusyError
            When a task keeps the devices for longer than ``wait_s``.
        """
        if not self.lock.acquire(timeout=-1 if wait_s is None else max(float(wait_s), 0.0)):
            raise DevicesBusyError(
                "the devices are in use by a running task (a correction, calibration or dataset): "
                "try again when it has finished, or cancel it"
            )
        try:
            yield
        finally:
            self.lock.release()

    @property
    def exc_rad(self) -> np.ndarray:
        """Coefficients the excitation half shows: ``(J,)`` radians, a copy of the record.

        The microscope's record; zeros without a microscope.
        """
        scope = self._microscope
        return np.zeros(self.n_modes) if scope is None else scope.exc_rad

    @property
    def det_rad(self) -> np.ndarray:
        """Coefficients the detection half shows (``(J,)`` radians; see :attr:`exc_rad`)."""
        scope = self._microscope
        return np.zeros(self.n_modes) if scope is None else scope.det_rad

    def display(self, exc_rad: Any, det_rad: Any, step: str = "display") -> None:
        """Show coefficients (radians) on both halves under the lock and wait until settled.

        ``None`` is a flat half; to keep a half, pass what it shows (``rig.det_rad``). One
        step of :attr:`history`, named ``step``.
        """
        with self.step(step) as scope:
            scope.display(exc_rad, det_rad)

    @contextlib.contextmanager
    def step(self, name: str, wait_s: float | None = None) -> Iterator[Microscope]:
        """One user action on the microscope: the lock (:meth:`hold`) and one step.

        A failure or a cancel (any exception) in the block shows again exactly what the SLM
        showed before it, frame, record and calibration
        (:meth:`Microscope.transaction <napari_reflao.acquisition.Microscope.transaction>`);
        :meth:`undo` undoes the whole block. Yields the microscope.

        Raises
        ------
        NoMicroscopeError
            Without a microscope.
        DevicesBusyError
            When another task keeps the devices longer than ``wait_s``.
        """
        scope = self.require_microscope()
        with self.hold(wait_s), scope.transaction(name):
            yield scope

    @property
    def history(self) -> tuple[str, ...]:
        """The actions :meth:`undo` can go back, oldest first (none without a microscope)."""
        scope = self._microscope
        return () if scope is None else scope.history

    def undo(self, wait_s: float | None = None) -> str | None:
        """Show what the SLM showed before the last action (under the lock); its name.

        ``None`` when there is nothing to undo.
        """
        scope = self.require_microscope()
        with self.hold(wait_s):
            return scope.undo()

    def read_back(self) -> tuple[np.ndarray, np.ndarray]:
        """Fit the coefficients to the frame the SLM holds (set behind the microscope's back).

        The frame is shown again through :meth:`Microscope.display_frame
        <napari_reflao.acquisition.Microscope.display_frame>`, which makes the fit the
        microscope's record. Python SLM devices only. Returns ``(exc_rad, det_rad)``.
        """
        scope = self.require_microscope()
        with self.lock:
            scope.display_frame(np.asarray(self.core.getSLMImage(scope.slm)))
            return scope.exc_rad, scope.det_rad

    def snap_stack(self) -> np.ndarray:
        """One focus stack ``(P, M, M)`` uint8 (under the lock)."""
        scope = self.require_microscope()
        with self.lock:
            return scope.snap_stack()


class LockedAcquisition:
    """The rig's microscope for ``iter_generate(backend="devices")``, sharing the devices fairly.

    A chunk of samples is acquired under :attr:`Rig.lock` (:meth:`acquire`, the microscope's
    pipelined batch: no other display comes between a sample's display and its snap), and the
    lock is free between chunks, so a live view or an SLM edit is not locked out of a run that
    takes hours. The microscope's record (and so :attr:`Rig.slm_changed`) is updated once per
    chunk.

    Parameters
    ----------
    rig
        The rig whose microscope acquires (:class:`NoMicroscopeError` without one).
    check
        Called before each chunk, display and sample; raising there (a cancel) stops the run
        between samples.
    on_snap
        Called with the number of focus stacks snapped so far, after each (a progress bar's
        finer step).
    """

    def __init__(self, rig: Rig, *, check: Callable[[], None] | None = None,
                 on_snap: Callable[[int], None] | None = None) -> None:
        self._rig = rig
        self._scope = rig.require_microscope()
        self._check = check or (lambda: None)
        self._on_snap = on_snap or (lambda n: None)
        self.snaps = 0
        """Focus stacks snapped so far."""
        self.stack_shape = self._scope.stack_shape
        """``(P, M, M)``: the microscope's focus stack."""

    def describe(self) -> dict[str, Any]:
        """The microscope's description (what a dataset store records of its devices)."""
        return self._scope.describe()

    def acquire(self, pairs: Iterable[Any]) -> Iterator[np.ndarray]:
        """One focus stack ``(P, M, M)`` uint8 per ``(exc_rad, det_rad)`` pair (radians), locked.

        The lock is held until the generator is exhausted or closed.
        """
        self._check()
        with self._rig.lock:
            stacks = self._scope.acquire(pairs)
            try:
                for stack in stacks:
                    self._count()
                    yield stack
                    self._check()
            finally:  # the microscope's generator records what the SLM shows as it closes
                close = getattr(stacks, "close", None)
                if close is not None:
                    close()

    def display(self, exc_rad: Any, det_rad: Any) -> None:
        """Show coefficients (``(J,)`` radians each; ``None`` a flat half) under the lock."""
        self._check()
        with self._rig.lock:
            self._scope.display(exc_rad, det_rad)

    def snap_stack(self) -> np.ndarray:
        """One focus stack ``(P, M, M)`` uint8 under the lock."""
        with self._rig.lock:
            stack = self._scope.snap_stack()
        self._count()
        return stack

    def _count(self) -> None:
        self.snaps += 1
        self._on_snap(self.snaps)
