"""The :class:`Microscope`: one pymmcore-plus core seen as SLM + focus-stack cameras.

It is also the one record of what each SLM half shows (:attr:`Microscope.exc_rad`,
:attr:`Microscope.det_rad`, :attr:`Microscope.slm_changed`): every display through it updates
the record, so nothing above it keeps its own copy; and of what it showed before each step
(:meth:`Microscope.transaction`, :meth:`Microscope.undo`).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from psygnal import Signal

from napari_reflao._util import check_float
from napari_reflao.acquisition._counts import FrameCounts, RigTiming
from napari_reflao.acquisition._devices import (
    CameraSwitch,
    camera_axes,
    find_bench,
    find_cameras,
    find_two_photon,
    slm_layout,
)
from napari_reflao.acquisition._history import SLMHistory
from napari_reflao.acquisition._mda import StackMDAEngine
from napari_reflao.acquisition._notifications import (
    stop_notifications,
    stop_notifications_at_exit,
)
from napari_reflao.acquisition._steps import _Steps
from napari_reflao.acquisition._system import _SystemCorrection
from napari_reflao.devices import find_config, load_config
from napari_reflao.slm import (
    FastPatternRenderer,
    check_frame,
    coefficient_vector,
    coefficients_from_frame,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Sequence
    from concurrent.futures import Future

    import useq

    from napari_reflao.slm import SLMLayout


class CameraError(RuntimeError):
    """A camera failed or timed out while snapping; ``camera`` is its label."""

    def __init__(self, camera: str, message: str) -> None:
        self.camera = camera
        super().__init__(f"camera {camera!r} failed to deliver an image: {message}")


class Microscope(_Steps, _SystemCorrection):
    """A reflected-light AO microscope driven through a pymmcore-plus core.

    Parameters
    ----------
    core
        A ``UniMMCore`` with a config loaded (see :func:`from_config`).
    cameras
        Camera labels snapped in turn, one plane each, in stack order; or one label of a
        camera with several channels (Multi Camera). Default: the current camera if it has
        several channels, else every camera with a ``FocalPlaneOffset_rad`` property (the
        simulated ones), ordered by that offset.
    slm
        SLM label (default: the core's SLM device).
    stack_size_px
        Side ``M`` of each stack plane (pixels); default the simulated bench's
        ``StackSize_px``, else 192.
    axis_px
        Where the optical axis lies on the sensors, ``(x, y)`` pixels (between pixels for
        even-sized crops), one pair for all cameras or a mapping label -> pair. Default: the
        centre of each camera's image when the microscope is built.
    n_modes
        Zernike modes ``J`` the pattern renderer and the SLM record start with (both grow when
        coefficients with more modes come); at least 2.
    two_photon
        Label of the two-photon detector (a laser-scanning two-photon image delivered as a
        camera, one frame per :meth:`snap_two_photon`); ``None`` (default): the camera whose
        ``ReflaoRole`` property is ``TwoPhoton`` (the simulated one), else a camera labelled
        ``TwoPhoton``, else none; ``False``: none. Never one of the stack cameras.
    two_photon_frame_ms
        Time of one two-photon frame on the rig (milliseconds), for :attr:`timing`; default the
        detector's ``FrameTime_ms`` property if it has one, else its ``Exposure``.
    z_move_ms
        Time of one axial move of the reflector / focus stage (milliseconds), for
        :attr:`timing`.

    Notes
    -----
    The SLM patterns are drawn with the SLM device's geometry properties (the calibration);
    on the simulated rig the bench's physical layout defaults to the same values.

    **What the SLM shows.** The microscope is the one record of the coefficients each half
    shows: :attr:`exc_rad` and :attr:`det_rad` (``(J,)`` radians, piston 0), updated by
    :meth:`display`, :meth:`display_frame`, :meth:`acquire` and the MDA engine, each time with
    :attr:`slm_changed`. Building a microscope shows a flat frame, so the record starts true
    (zeros). A display the SLM refuses leaves the record as it was. Frames sent to the core
    directly (``setSLMImage``) bypass the record.

    **The system correction.** :meth:`use_rig` (or :meth:`set_system_correction`) puts the
    rig's own excitation correction beneath every excitation pattern
    (:attr:`system_exc_rad`): the SLM shows ``exc_rad + system_exc_rad`` on the excitation
    half, and the record, the stacks and every estimate speak of the pattern above it.

    **Steps, undo.** A step is one action (:meth:`transaction`; a :meth:`display`,
    :meth:`display_frame` or :meth:`acquire` outside one is a step of its own). A failure or a
    cancel (any exception) inside a step shows again exactly what the SLM showed before it:
    the same frame on both halves, the same record and the same calibration (pupil centres,
    radii, rotation, flip, 2 pi grey level). :meth:`undo` goes back one step;
    :attr:`history` names the steps it can go back (the last :data:`HISTORY_STEPS
    <napari_reflao.acquisition.HISTORY_STEPS>`). MDA displays (:class:`StackMDAEngine`) are no
    steps.

    **What it did.** :attr:`counts` counts every SLM display, focus stack, camera frame,
    two-photon frame and axial move made through it (:class:`FrameCounts`); ``scope.counts -
    before`` is what a piece of work took, and :meth:`rig_time_s` the time a real rig needs
    for it at :attr:`timing`.
    """

    slm_changed = Signal(object, object)
    """``(exc_rad, det_rad)`` now shown (``(J,)`` radians each, copies); emitted after each
    successful display, in the thread that displayed."""
    history_changed = Signal()
    """A step was added to :attr:`history` or undone."""

    def __init__(
        self,
        core: Any,
        *,
        cameras: str | Sequence[str] | None = None,
        slm: str | None = None,
        stack_size_px: int | None = None,
        axis_px: tuple[float, float] | dict[str, tuple[float, float]] | None = None,
        n_modes: int = 28,
        two_photon: str | bool | None = None,
        two_photon_frame_ms: float | None = None,
        z_move_ms: float = 20.0,
    ) -> None:
        self.core = core
        self.slm = slm or core.getSLMDevice()
        if not self.slm:
            raise ValueError("the core has no SLM device; load a config with an SLM")
        self._counts = FrameCounts()
        self._counts_lock = threading.Lock()
        self.bench = find_bench(core)
        self.two_photon = find_two_photon(core, two_photon)
        self.cameras, self.multi_channel = find_cameras(core, cameras)
        if self.two_photon is not None and self.two_photon in self.cameras:
            raise ValueError(
                f"{self.two_photon!r} is the two-photon detector; it cannot also be a focus-stack "
                "camera (pass cameras=[...] or two_photon=...)"
            )
        for name, v in (("two_photon_frame_ms", two_photon_frame_ms), ("z_move_ms", z_move_ms)):
            if v is not None:
                check_float(v, name, ge=0, unit="ms")
        self._two_photon_frame_ms = None if two_photon_frame_ms is None else float(
            two_photon_frame_ms)
        self._z_move_ms = float(z_move_ms)
        if stack_size_px is not None and int(stack_size_px) < 1:
            raise ValueError(f"stack_size_px must be >= 1, got {stack_size_px}")
        self._stack_size = None if stack_size_px is None else int(stack_size_px)
        self._axis = camera_axes(core, self.cameras, axis_px)
        if int(n_modes) < 2:
            raise ValueError(f"n_modes must be >= 2, got {n_modes}")
        self._n_modes = int(n_modes)
        self._renderer: FastPatternRenderer | None = None
        self._owns_core = False
        self._history = SLMHistory()
        self._steps = threading.local()  # per thread: how deep inside transaction() it is
        self._frame: np.ndarray | None = None  # the frame shown (None: unknown, read it back)
        # (exc, det) shown, replaced as one tuple: a reader never sees halves of two displays
        self._shown = (np.zeros(self._n_modes), np.zeros(self._n_modes))
        self._system = np.zeros(self._n_modes)  # beneath every excitation pattern (use_rig)
        # what the SLM showed before is unknown (a pattern left by an earlier script): flatten
        self._show(np.zeros((core.getSLMHeight(self.slm), core.getSLMWidth(self.slm)), np.uint8))

    @property
    def stack_size_px(self) -> int:
        """Side ``M`` of each stack plane, pixels (the bench's ``StackSize_px`` by default)."""
        if self._stack_size is not None:
            return self._stack_size
        if self.bench:
            return int(self.core.getProperty(self.bench, "StackSize_px"))
        return 192

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(
        cls, path: str | Path, *, adapter_paths: Sequence[str] | None = None, **kwargs: Any
    ) -> Microscope:
        """A microscope on a fresh ``UniMMCore`` loaded from a config file.

        Parameters
        ----------
        path
            The ``.cfg`` file (e.g. ``mm_config/reflao_sim.cfg``).
        adapter_paths
            Device adapter folders for C++ devices (e.g.
            ``[mm_test_adapters.device_adapter_path()]``).
        **kwargs
            Passed to :class:`Microscope`.

        Raises
        ------
        napari_reflao.devices.ConfigError
            ``file:line: problem`` for a config that cannot load here.
        """
        from pymmcore_plus.experimental.unicore import UniMMCore

        core = UniMMCore()
        stop_notifications_at_exit(core)
        load_config(core, path, adapter_paths=adapter_paths)
        scope = cls(core, **kwargs)
        scope._owns_core = True
        found = find_config(path)  # a shipped config's bare name is where it was found
        scope.config_path = str(found if found is not None else Path(path).resolve())
        return scope

    config_path: str | None = None

    def close(self) -> None:
        """Unload the devices of a core this microscope created (:meth:`from_config`)."""
        if self._owns_core:
            self.core.unloadAllDevices()
            stop_notifications(self.core)
            self._owns_core = False

    def __enter__(self) -> Microscope:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _camera(self, label: str) -> CameraSwitch:
        return CameraSwitch(self.core, label)

    # ------------------------------------------------------------------ SLM
    @property
    def layout(self) -> SLMLayout:
        """The SLM calibration the patterns are drawn with (read from the SLM's properties)."""
        return slm_layout(self.core, self.slm)

    def _get_renderer(self, n_modes: int) -> FastPatternRenderer:
        layout = self.layout
        r = self._renderer
        if r is None or r.layout != layout or r.n_modes < n_modes:
            r = FastPatternRenderer(layout, max(n_modes, self._n_modes))
            self._renderer = r
        return r

    def frame(self, exc_rad: Any, det_rad: Any) -> np.ndarray:
        """The SLM frame (uint8, ``(height, width)``) for (exc, det) coefficients (radians).

        Drawn with the SLM device's current geometry properties; ``None`` for a flat half.
        """
        exc = self._beneath(exc_rad)
        sizes = [np.size(c) for c in (exc, det_rad) if c is not None]
        return self._get_renderer(max(sizes, default=2)).frame(exc, det_rad)

    @property
    def exc_rad(self) -> np.ndarray:
        """Coefficients the excitation (left) half shows: ``(J,)`` radians, a copy."""
        return self._shown[0].copy()

    @property
    def det_rad(self) -> np.ndarray:
        """Coefficients the detection (right) half shows: ``(J,)`` radians, a copy."""
        return self._shown[1].copy()

    def display(self, exc_rad: Any, det_rad: Any) -> None:
        """Show excitation and detection coefficients (``(J,)``, radians) and wait until settled.

        Parameters
        ----------
        exc_rad, det_rad
            Zernike coefficients (Noll ``Z_1 .. Z_J``, radians) of the left (excitation) and
            right (detection) SLM halves. ``None`` is a flat half (all zeros); to keep what a
            half shows, pass it back (``scope.display(new_exc, scope.det_rad)``).

        Raises
        ------
        ValueError
            For coefficients that are not a finite 1-D vector; the record stays as it was.
        """
        shown = self._as_record(exc_rad, det_rad)
        with self._own_step("display"):
            self._show(self.frame(exc_rad, det_rad))
            self._record(*shown)

    def display_frame(self, frame: np.ndarray) -> None:
        """Show a uint8 SLM frame and return once the SLM has settled.

        The record (:attr:`exc_rad`, :attr:`det_rad`) becomes the coefficients fitted to the
        frame (:func:`~napari_reflao.slm.coefficients_from_frame`, a few hundred ms): for a
        Zernike pattern, its coefficients to within grey-level quantisation; for any other
        frame, the Zernike pattern nearest to it. The frame is shown as it is (no system
        correction is added); the excitation record is what it shows minus
        :attr:`system_exc_rad`, as for every other display.

        Raises
        ------
        ValueError
            For a frame of the wrong shape or dtype (pymmcore-plus would cast a float frame to
            uint8 silently), or whose pupil circles lie outside the SLM halves (nothing to fit
            the record to); nothing is shown then.
        """
        layout = self.layout
        f = check_frame(frame, layout.shape)
        fitted = coefficients_from_frame(f, self._shown[0].size, layout)
        exc = fitted[0].copy()
        exc[: self._system.size] -= self._system[: exc.size]  # the record: above the system
        with self._own_step("display frame"):
            self._show(f)
            self._record(exc, fitted[1])

    def _show(self, frame: np.ndarray) -> None:
        """Check a frame, show it and wait until settled; raises before showing a bad frame."""
        core = self.core
        f = check_frame(frame, (core.getSLMHeight(self.slm), core.getSLMWidth(self.slm)))
        self._frame = None  # a device that fails half-way shows what it shows: read it back
        core.setSLMImage(self.slm, f)
        core.displaySLMImage(self.slm)
        self._frame = np.array(f, copy=True)
        self._count(slm_displays=1)
        self.wait_for_slm()

    def _as_record(self, exc_rad: Any, det_rad: Any) -> tuple[np.ndarray, np.ndarray]:
        """Checked ``(J,)`` copies of a pair (``None`` flat); ``J`` grows to the modes given."""
        sizes = [np.size(c) for c in (exc_rad, det_rad) if c is not None]
        n = max([self._shown[0].size, *sizes])
        return coefficient_vector(exc_rad, n, "exc_rad"), coefficient_vector(det_rad, n, "det_rad")

    def _record(self, exc: np.ndarray, det: np.ndarray) -> None:
        """The SLM now shows ``(exc, det)`` (fresh ``(J,)`` vectors): record it, tell listeners."""
        self._shown = (exc, det)
        self.slm_changed.emit(exc.copy(), det.copy())

    def _record_event(self, event: useq.MDAEvent) -> None:
        """Record what an MDA event's SLM image shows (see :class:`StackMDAEngine`)."""
        shown = event.metadata.get("reflao")
        frame = np.asarray(event.slm_image)
        layout = self.layout
        # the frame shown, for a step's state (None: read back from the device when needed)
        self._frame = (np.array(frame, copy=True)
                       if frame.dtype == np.uint8 and frame.shape == layout.shape else None)
        if shown is not None:  # an event of :meth:`mda_events`: its coefficients
            self._record(*self._as_record(shown.get("exc_rad"), shown.get("det_rad")))
            return
        if frame.ndim == 0:  # one grey level everywhere: a uniform phase, flat
            self._record(*self._as_record(None, None))
        elif self._frame is not None:
            fitted = coefficients_from_frame(frame, self._shown[0].size, layout)
            self._record(fitted[0], fitted[1])
        # else pymmcore-plus refused the frame (it only logs that): the SLM shows what it showed

    def wait_for_slm(self) -> None:
        """Wait until the SLM's displayed pattern has settled.

        Sleeps the SLM's ``SettleRemaining_ms`` (when it has one), then ``waitForDevice``
        (which polls only every 10 ms in pymmcore-plus 0.18.1).
        """
        core = self.core
        if core.hasProperty(self.slm, "SettleRemaining_ms"):
            remaining_ms = float(core.getProperty(self.slm, "SettleRemaining_ms"))
            if remaining_ms > 0:
                time.sleep(remaining_ms / 1e3 + 5e-5)
        core.waitForDevice(self.slm)

    # ------------------------------------------------------------------ cameras
    @property
    def n_planes(self) -> int:
        """Planes per focus stack (cameras, or channels of the multi-channel camera)."""
        if self.multi_channel:
            with self._camera(self.cameras[0]):
                return int(self.core.getNumberOfCameraChannels())
        return len(self.cameras)

    @property
    def stack_shape(self) -> tuple[int, int, int]:
        """Shape of :meth:`snap_stack`: ``(planes, M, M)``."""
        return (self.n_planes, self.stack_size_px, self.stack_size_px)

    def snap_frames(self) -> Iterator[tuple[str, np.ndarray]]:
        """Snap every plane: yield ``(camera label, full camera image)`` in stack order.

        Raises
        ------
        CameraError
            When a camera fails or times out (naming it).
        """
        core = self.core
        if self.multi_channel:
            label = self.cameras[0]
            with self._camera(label):
                n = core.getNumberOfCameraChannels()
                try:
                    core.snapImage()
                except Exception as e:
                    phys = [core.getCameraChannelName(i) for i in range(n)]
                    raise CameraError(f"{label} ({', '.join(phys)})", str(e)) from e
                self._count(stacks=1, camera_frames=n)
                for i in range(n):
                    try:
                        img = core.getImage(i)
                    except Exception as e:
                        raise CameraError(core.getCameraChannelName(i), str(e)) from e
                    yield label, img
            return
        previous = core.getCameraDevice()
        try:
            for k, label in enumerate(self.cameras):
                if core.getCameraDevice() != label:
                    core.setCameraDevice(label)
                try:
                    core.snapImage()
                    img = core.getImage()
                except Exception as e:
                    raise CameraError(label, str(e)) from e
                # the rig exposes a stack's planes together: one stack, one frame per plane
                self._count(stacks=int(k == 0), camera_frames=1)
                yield label, img
        finally:
            if previous and core.getCameraDevice() != previous:
                core.setCameraDevice(previous)

    def crop(self, image: np.ndarray, camera: str) -> np.ndarray:
        """The ``M x M`` stack plane around the optical axis of a camera image.

        ``image`` is what ``camera`` delivered (its ROI, if any, is taken into account).
        """
        m = self.stack_size_px
        ax, ay = self._axis[camera]
        rx, ry, *_ = (int(v) for v in self.core.getROI(camera))
        x0 = round(ax - rx - m / 2.0)
        y0 = round(ay - ry - m / 2.0)
        h, w = image.shape[:2]
        if x0 < 0 or y0 < 0 or x0 + m > w or y0 + m > h:
            raise ValueError(
                f"camera {camera!r}: its {w} x {h} image (ROI at {rx}, {ry}) does not contain the "
                f"{m} x {m} crop around the optical axis at ({ax:g}, {ay:g}) px"
            )
        return image[y0 : y0 + m, x0 : x0 + m]

    def snap_stack(self) -> np.ndarray:
        """Snap a focus stack ``(P, M, M)`` uint8 (planes before / at / behind focus).

        Raises
        ------
        CameraError
            When a camera fails or times out (naming it).
        """
        planes = [self.crop(img, label) for label, img in self.snap_frames()]
        out = np.stack(planes)
        if out.dtype != np.uint8:
            raise CameraError(
                ", ".join(self.cameras), f"images are {out.dtype}, expected 8-bit (uint8)"
            )
        return out

    # ------------------------------------------------------------------ two-photon detector
    def _require_two_photon(self) -> str:
        if self.two_photon is None:
            raise ValueError(
                "this microscope has no two-photon detector: add one to the config (a laser-"
                "scanning two-photon image delivered as a camera labelled 'TwoPhoton', see "
                "docs/hardware.md) or pass two_photon=<camera label>"
            )
        return self.two_photon

    def snap_two_photon(self) -> np.ndarray:
        """Snap one two-photon frame (``(rows, cols)``, as the detector delivers it).

        The frame shows the sample under the excitation the SLM shows now (:meth:`display`
        waits until it settled). Counted in :attr:`counts` (``two_photon_frames``).

        Raises
        ------
        ValueError
            Without a two-photon detector (:attr:`two_photon` is ``None``).
        CameraError
            When the detector fails or times out.
        """
        label = self._require_two_photon()
        core = self.core
        with self._camera(label):
            try:
                core.snapImage()
                img = np.asarray(core.getImage())
            except Exception as e:
                raise CameraError(label, str(e)) from e
        self._count(two_photon_frames=1)
        return img

    @property
    def two_photon_frame_ms(self) -> float:
        """Time of one two-photon frame on the rig (milliseconds; see the constructor)."""
        if self._two_photon_frame_ms is not None:
            return self._two_photon_frame_ms
        label = self._require_two_photon()
        if self.core.hasProperty(label, "FrameTime_ms"):
            return float(self.core.getProperty(label, "FrameTime_ms"))
        return float(self.core.getExposure(label))

    # ------------------------------------------------------------------ counts
    def _count(self, **increments: int) -> None:
        with self._counts_lock:
            self._counts = counts = self._counts + FrameCounts(**increments)
        for hook in tuple(getattr(self._steps, "hooks", ())):
            hook(counts)

    @contextlib.contextmanager
    def watching(self, hook: Callable[[FrameCounts], None]) -> Iterator[None]:
        """Call ``hook(counts)`` after every display, frame and move of this thread in the block.

        ``counts`` is :attr:`counts` then. For progress (frames taken so far) and for a cancel
        in the middle of a library call that has no hook of its own (a hybrid correction): an
        exception the hook raises stops the work right there, and the :meth:`transaction`
        around it shows again what the SLM showed before.
        """
        hooks = getattr(self._steps, "hooks", None)
        if hooks is None:
            hooks = self._steps.hooks = []
        hooks.append(hook)
        try:
            yield
        finally:
            hooks.remove(hook)

    @property
    def counts(self) -> FrameCounts:
        """Everything done through this microscope so far (:class:`FrameCounts`)."""
        return self._counts

    @property
    def timing(self) -> RigTiming:
        """The rig's times per action, from the devices (:class:`RigTiming`).

        Settle: the SLM's ``SettleTime_ms`` (0 if it has none); camera exposure: the first
        stack camera's ``Exposure``; two-photon frame: :attr:`two_photon_frame_ms` (0 without
        a detector); axial move: the constructor's ``z_move_ms``.
        """
        core = self.core
        settle = (float(core.getProperty(self.slm, "SettleTime_ms"))
                  if core.hasProperty(self.slm, "SettleTime_ms") else 0.0)
        exposure = float(core.getExposure(self.cameras[0]))
        frame = self.two_photon_frame_ms if self.two_photon is not None else 0.0
        return RigTiming(settle_ms=settle, camera_exposure_ms=exposure,
                         two_photon_frame_ms=frame, z_move_ms=self._z_move_ms)

    def rig_time_s(self, counts: FrameCounts) -> float:
        """Seconds a real rig needs for ``counts`` at :attr:`timing`."""
        return counts.rig_time_s(self.timing)

    def acquire(self, coefficients: Iterable[Any]) -> Iterator[np.ndarray]:
        """Display each ``(exc_rad, det_rad)`` pair in turn and yield its focus stack.

        The same as ``display(exc, det); snap_stack()`` per pair, but the next pair's SLM frame
        is drawn in a worker thread while the current pattern settles (the settle wait is
        idle time), so a batch runs faster than the loop. The SLM calibration is read once,
        at the start.

        Parameters
        ----------
        coefficients
            ``(N, 2, J)`` array or an iterable of ``(exc_rad, det_rad)`` pairs (radians).

        Yields
        ------
        ndarray
            ``(P, M, M)`` uint8 per pair, in order.

        Notes
        -----
        The record (:attr:`exc_rad`, :attr:`det_rad`, :attr:`slm_changed`) is updated once,
        when the generator ends (exhausted, failed or closed), to the last pair shown: one
        signal per batch, not per pair.
        """
        pairs = iter(coefficients)
        first = next(pairs, None)
        if first is None:
            return
        core = self.core
        shape = (core.getSLMHeight(self.slm), core.getSLMWidth(self.slm))
        sizes = [np.size(c) for c in first if c is not None]
        renderer = self._get_renderer(max([*sizes, self._system.size], default=2))

        def draw(pair: Any) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
            exc, det = pair
            need = max([np.size(c) for c in (exc, det) if c is not None], default=2)
            if need > renderer.n_modes:
                raise ValueError(
                    f"coefficients have {need} modes, the first pair had {renderer.n_modes}"
                )
            return renderer.frame(self._beneath(exc), det), self._as_record(exc, det)

        shown: tuple[np.ndarray, np.ndarray] | None = None
        own_step = self._depth() == 0
        start = self.state()
        try:
            with ThreadPoolExecutor(max_workers=1) as pool:
                pending: Future[Any] | None = pool.submit(draw, first)
                while pending is not None:
                    frame, pair = pending.result()
                    frame = check_frame(frame, shape)
                    self._frame = None
                    core.setSLMImage(self.slm, frame)
                    core.displaySLMImage(self.slm)
                    self._frame = np.array(frame, copy=True)
                    self._count(slm_displays=1)
                    shown = pair
                    nxt = next(pairs, None)
                    pending = None if nxt is None else pool.submit(draw, nxt)
                    self.wait_for_slm()
                    yield self.snap_stack()
        except Exception as e:  # a step of its own fails whole: the SLM shows what it showed
            if own_step and shown is not None:
                shown = None
                self._restore_after(start, e)
            raise
        finally:
            if shown is not None:
                self._record(*shown)
                if own_step:
                    self._push("acquire", start)

    def _z_control(self) -> tuple[str, str | None, float]:
        """(kind, label, current z): the bench mirror, or the focus stage."""
        core = self.core
        if self.bench:
            return "bench", self.bench, float(core.getProperty(self.bench, "MirrorZ_um"))
        focus = core.getFocusDevice()
        if focus:
            return "focus", focus, float(core.getPosition(focus))
        raise ValueError(
            "snap_stacks needs a simulated bench (mirror z) or a focus stage; this core has none"
        )

    def _set_z(self, kind: str, label: str | None, z_um: float) -> None:
        core = self.core
        if kind == "bench":
            core.setProperty(label, "MirrorZ_um", float(z_um))
        else:
            core.setPosition(label, float(z_um))
            core.waitForDevice(label)
        self._count(z_moves=1)

    def snap_stacks(self, z_offsets_um: Sequence[float]) -> np.ndarray:
        """Focus stacks at several axial positions, ``(Z, P, M, M)`` uint8.

        Parameters
        ----------
        z_offsets_um
            Offsets (micrometres) added to the simulated bench's ``MirrorZ_um`` (positive:
            mirror away from the objective), or, without a bench, to the focus stage position
            (the sign then follows the stage's focus direction). The position is restored.
        """
        offsets = [float(z) for z in z_offsets_um]
        if not offsets or not all(math.isfinite(z) for z in offsets):
            raise ValueError(f"z_offsets_um must be finite numbers, got {z_offsets_um!r}")
        kind, label, z0 = self._z_control()
        out = []
        try:
            for dz in offsets:
                self._set_z(kind, label, z0 + dz)
                out.append(self.snap_stack())
        finally:
            self._set_z(kind, label, z0)
        return np.stack(out)

    # ------------------------------------------------------------------ MDA
    def mda_events(
        self,
        coefficients: Iterable[Any],
        z_offsets_um: Sequence[float] | None = None,
    ) -> Iterator[useq.MDAEvent]:
        """useq-schema events that display each coefficient pair and snap the stack.

        Parameters
        ----------
        coefficients
            ``(N, 2, J)`` array or an iterable of ``(exc_rad, det_rad)`` pairs (radians).
        z_offsets_um
            Optional axial offsets per pair (see :meth:`snap_stacks`); as bench
            ``MirrorZ_um`` properties or focus ``z_pos``.

        Yields
        ------
        useq.MDAEvent
            Index ``{"t": i}`` (and ``"z": k``), ``slm_image`` the frame on this SLM, and
            ``metadata["reflao"]`` the coefficients. Generated lazily (a frame is 2.2 MB).
        """
        import useq

        zs: list[float | None] = (
            [None] if z_offsets_um is None else [float(z) for z in z_offsets_um]
        )
        kind = label = None
        z0 = 0.0
        if z_offsets_um is not None:
            kind, label, z0 = self._z_control()
        for i, pair in enumerate(coefficients):
            exc, det = pair
            frame = self.frame(exc, det)
            slm_image = useq.SLMImage(data=frame, device=self.slm)
            for k, dz in enumerate(zs):
                index: dict[str, int] = {"t": i}
                extra: dict[str, Any] = {}
                if dz is not None:
                    index["z"] = k
                    if kind == "bench":
                        extra["properties"] = [(label, "MirrorZ_um", z0 + dz)]
                    else:
                        extra["z_pos"] = z0 + dz
                meta = {
                    "reflao": {
                        "exc_rad": None if exc is None else np.asarray(exc, float).tolist(),
                        "det_rad": None if det is None else np.asarray(det, float).tolist(),
                        "z_offset_um": dz,
                    }
                }
                yield useq.MDAEvent(
                    index=index,  # type: ignore[arg-type]
                    slm_image=slm_image,
                    metadata=meta,
                    **extra,
                )

    def mda_engine(self, install: bool = True) -> StackMDAEngine:
        """A :class:`StackMDAEngine` for this microscope, set on ``core.mda`` when ``install``."""
        engine = StackMDAEngine(self)
        if install:
            self.core.mda.set_engine(engine)
        return engine

    def run_mda(
        self,
        coefficients: Iterable[Any],
        *,
        z_offsets_um: Sequence[float] | None = None,
        output: Any = None,
        **kwargs: Any,
    ) -> None:
        """Run :meth:`mda_events` with ``core.mda.run`` (blocking) on a :class:`StackMDAEngine`.

        ``output`` and ``kwargs`` go to ``core.mda.run`` (a path, an ``ome_writers``
        settings object, or a handler with ``frameReady``). The previous engine is restored.
        """
        mda = self.core.mda
        previous = mda.engine
        mda.set_engine(StackMDAEngine(self))
        try:
            mda.run(self.mda_events(coefficients, z_offsets_um), output=output, **kwargs)
        finally:
            if previous is not None:
                mda.set_engine(previous)

    def describe(self) -> dict[str, Any]:
        """Plain-data summary (devices, stack shape, SLM calibration; for dataset metadata)."""
        return {
            "class": type(self).__name__,
            "config": self.config_path,
            "slm": self.slm,
            "cameras": list(self.cameras),
            "multi_channel": self.multi_channel,
            "two_photon": self.two_photon,
            "bench": self.bench,
            "stack_shape": list(self.stack_shape),
            "axis_px": {k: list(v) for k, v in self._axis.items()},
            "slm_layout": asdict(self.layout),
            "system_exc_rad": self._system.tolist(),
        }


def from_config(path: str | Path, **kwargs: Any) -> Microscope:
    """A :class:`Microscope` on a fresh core loaded from ``path``.

    See :meth:`Microscope.from_config` (``kwargs``: ``adapter_paths`` and the
    :class:`Microscope` options).
    """
    return Microscope.from_config(path, **kwargs)
