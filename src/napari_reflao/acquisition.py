"""The microscope as a script sees it: show (exc, det) coefficients, snap focus stacks, run MDAs.

A :class:`Microscope` wraps a pymmcore-plus core loaded from a config (simulated or real)::

    from napari_reflao.acquisition import from_config

    scope = from_config("mm_config/reflao_sim.cfg")
    scope.display(exc_rad, det_rad)   # coefficients -> SLM frame -> displayed, settled
    stack = scope.snap_stack()        # (3, 192, 192) uint8: before / at / behind focus

- **Display.** Coefficients become a frame with a pattern renderer built from the SLM device's
  geometry properties (``ExcCentreX_px`` ...), go to the SLM with ``setSLMImage`` /
  ``displaySLMImage``, and the call returns only once the liquid crystal has settled (it sleeps
  the SLM's ``SettleRemaining_ms``, then ``waitForDevice``): a stack snapped right after
  :meth:`Microscope.display` never sees a half-formed pattern.
- **Cameras.** Either a list of camera labels snapped in turn (the simulated rig: pymmcore-plus
  0.18 cannot stream two Python cameras at once), or one camera with several channels (Micro-
  Manager's Multi Camera combining the rig's three cameras). Each image is cropped to the
  ``M x M`` stack plane around the optical axis (the image centre by default).
- **Several z.** :meth:`Microscope.snap_stacks` moves the simulated bench's mirror, or the focus
  stage when there is no bench.
- **MDA.** :meth:`Microscope.mda_events` yields useq-schema ``MDAEvent`` s carrying the SLM frames
  (``useq.SLMImage``); :meth:`Microscope.run_mda` runs them through ``core.mda.run`` with a
  :class:`StackMDAEngine` (waits for the SLM, snaps every camera), so pymmcore-plus writers and
  handlers apply.

A camera that fails or times out raises :class:`CameraError`, naming the camera.
"""

from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pymmcore_plus import DeviceType
from pymmcore_plus.mda import MDAEngine

from napari_reflao._blas import one_blas_thread
from napari_reflao.devices import GEOMETRY_PROPERTIES, check_slm_frame, load_config
from napari_reflao.optics.zernike import noll_to_nm, zernike
from napari_reflao.slm import PatternRenderer, SLMGeometry, SLMLayout

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence
    from concurrent.futures import Future

    import useq

__all__ = ["CameraError", "Microscope", "StackMDAEngine", "from_config"]


class CameraError(RuntimeError):
    """A camera failed or timed out while snapping; ``camera`` is its label."""

    def __init__(self, camera: str, message: str) -> None:
        self.camera = camera
        super().__init__(f"camera {camera!r} failed to deliver an image: {message}")


# ------------------------------------------------------------------------------ fast frames
_RIM = 1 << 14  # rim-angle table size of _FastPatternRenderer
_RECENT_HALVES = 2  # halves kept per side: a fixed half, or the last two of a revert
_BAND_ROWS = 192  # rows drawn at a time: 192 x 960 float32 = 737 kB, inside a core's L2


class _FastPatternRenderer(PatternRenderer):
    """:class:`PatternRenderer` frames in a few milliseconds instead of ~20.

    Inside a half's pupil circle the pattern ``sum_j c_j Z_j`` is a polynomial of total degree
    ``n_max`` in the pattern coordinates, hence in the pixel coordinates (the geometry is
    affine): on the pixel grid it is ``V P U^T`` with ``(n_max + 1)``-column Chebyshev factors
    ``U`` (columns) and ``V`` (rows) -- a rank-7 product for 28 modes. Outside the circle the
    pattern holds its rim value (``rho`` clamped to 1), a function of the angle only: a table of
    16384 rim angles, linearly interpolated (error < 1e-6 rad). The grey levels equal
    :meth:`PatternRenderer.frame` except where float32 rounding moves a pixel across a
    grey-level boundary (one level, ~1e-4 of the pixels).

    The two halves are drawn at the same time: the excitation half on a shared worker thread
    (:func:`_frame_pool`), the detection half by the caller, each into its own columns of the
    frame (numpy releases the GIL in this work). If the worker has not started the excitation
    half by the time the caller is done (busy with another frame, or not scheduled yet), the
    caller draws it too. Each pixel is computed the same way either way, so the frame does not
    depend on which thread drew it; :meth:`frame` may be called from several threads.

    The last two halves drawn on each side are kept: a half whose coefficients did not change
    (the flat excitation of a detection dataset, the fixed detection half of a guide-star loop,
    a revert) is copied, not drawn again.
    """

    def __init__(self, layout: SLMLayout | None = None, n_modes: int = 28) -> None:
        super().__init__(layout, n_modes)
        self._plans: dict[str, tuple[Any, ...]] = {}
        # the last halves drawn, per half: (coefficient bytes, read-only uint8 half)
        self._recent: dict[str, list[tuple[bytes, np.ndarray]]] = {"exc": [], "det": []}
        self._recent_lock = threading.Lock()

    def _recall(self, half: str, coef: np.ndarray) -> np.ndarray | None:
        key = coef.tobytes()
        with self._recent_lock:
            for k, drawn in self._recent[half]:
                if k == key:
                    return drawn
        return None

    def _remember(self, half: str, coef: np.ndarray, drawn: np.ndarray) -> None:
        drawn.setflags(write=False)
        with self._recent_lock:
            recent = self._recent[half]
            recent.insert(0, (coef.tobytes(), drawn))
            del recent[_RECENT_HALVES:]

    def _plan(self, half: str) -> tuple[Any, ...]:
        if half not in self._plans:
            geometry = self.layout.geometry(half)
            self._plans[half] = _half_plan(geometry, self.layout.half_shape, self.n_modes)
        return self._plans[half]

    def _coefficients(self, half: str, c: Any) -> np.ndarray:
        """Checked coefficients of one half -> modes ``Z_2 .. Z_J`` in grey levels."""
        return self._modes(half, c) * (self.layout.geometry(half).grey_2pi / (2 * np.pi))

    def _draw_half(self, frame: np.ndarray, half: str, coef: np.ndarray) -> None:
        """Write one half's grey levels (``coef`` from :meth:`_coefficients`) into ``frame``.

        Band by band (:data:`_BAND_ROWS` rows): each band's float work stays in the core's cache
        from the polynomial product to the 8-bit write.
        """
        lay = self.layout
        tensor, cheb_u, cheb_v, bands, rim = self._plan(half)
        p = (tensor @ coef).astype(np.float32)  # p[a, b] of T_a(u) T_b(v), grey levels
        right = p.T @ cheb_u.T  # (deg + 1, cols)
        t = rim @ coef
        t0 = t[:-1].astype(np.float32)
        dt = np.diff(t).astype(np.float32)
        grey_2pi = lay.geometry(half).grey_2pi
        out = frame[:, lay.window(half)]
        # K = 7 products: on one BLAS thread (two wait for a core on a busy machine)
        with one_blas_thread():
            for r0, r1, outside, i0, w in bands:
                levels = cheb_v[r0:r1] @ right  # (rows, cols)
                val = dt[i0]
                val *= w
                val += t0[i0]
                levels.ravel()[outside] = val  # outside: boolean mask (faster than indices)
                np.rint(levels, out=levels)
                if grey_2pi == 256:
                    # int32 -> uint8 assignment wraps modulo 256: the phase wrap, on integers
                    out[r0:r1] = levels.astype(np.int32)
                else:
                    out[r0:r1] = np.remainder(levels.astype(np.int32), grey_2pi)

    def frame(self, exc_rad: np.ndarray | None, det_rad: np.ndarray | None) -> np.ndarray:
        """The uint8 frame for (exc, det) coefficients (radians; ``None`` = flat half)."""
        lay = self.layout
        frame = np.zeros(lay.shape, dtype=np.uint8)
        jobs = []
        for half, c in (("exc", exc_rad), ("det", det_rad)):
            if c is None:
                continue
            coef = self._coefficients(half, c)
            drawn = self._recall(half, coef)
            if drawn is not None:  # a half shown a moment ago (a fixed half, a revert)
                frame[:, lay.window(half)] = drawn
            else:
                jobs.append((half, coef))
                self._plan(half)  # built here, not on the worker
        if len(jobs) == 2:
            other = _frame_pool().submit(self._draw_half, frame, *jobs[0])
            try:
                self._draw_half(frame, *jobs[1])
            finally:
                if other.cancel():  # not started by the worker: draw it here
                    self._draw_half(frame, *jobs[0])
                else:
                    other.result()  # re-raises what went wrong on the worker
        else:
            for job in jobs:
                self._draw_half(frame, *job)
        for half, coef in jobs:
            self._remember(half, coef, frame[:, lay.window(half)].copy())
        if lay.lut is not None:
            frame = np.asarray(lay.lut, dtype=np.uint8)[frame]
        return frame


_POOL: tuple[int, ThreadPoolExecutor] | None = None
_POOL_LOCK = threading.Lock()


def _frame_pool() -> ThreadPoolExecutor:
    """The one-thread executor that draws excitation halves, created on first use.

    One per process (a forked child makes its own). Its thread waits idle between frames and
    is joined at interpreter exit (``concurrent.futures`` shuts its executors down).
    """
    global _POOL
    pool = _POOL
    if pool is not None and pool[0] == os.getpid():
        return pool[1]
    with _POOL_LOCK:
        if _POOL is None or _POOL[0] != os.getpid():
            _POOL = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="reflao-frame"))
        return _POOL[1]


@lru_cache(maxsize=4)
def _half_plan(g: SLMGeometry, half_shape: tuple[int, int], n_modes: int) -> tuple[Any, ...]:
    """Constants of one SLM half for :class:`_FastPatternRenderer` (4 kept, shared)."""
    rows, cols = half_shape
    modes = range(2, n_modes + 1)
    deg = max(noll_to_nm(j)[0] for j in modes)
    u = (np.arange(cols) - g.centre_x_px) / g.radius_px
    v = (np.arange(rows) - g.centre_y_px) / g.radius_px
    s = max(1.0, float(np.abs(u).max()), float(np.abs(v).max()))
    pairs = [(a, b) for a in range(deg + 1) for b in range(deg + 1 - a)]
    # exact fit of each mode by the total-degree Chebyshev basis on points of the disk
    n_r, n_t = 3 * deg + 6, 6 * deg + 8
    rr = np.sqrt((np.arange(n_r) + 0.5) / n_r)
    tt = (np.arange(n_t) + 0.5) * (2 * np.pi / n_t)
    rho, th = (a.ravel() for a in np.meshgrid(rr, tt))
    px, py = g.pattern_to_pixel(rho * np.cos(th), rho * np.sin(th))
    cu = np.polynomial.chebyshev.chebvander((px - g.centre_x_px) / g.radius_px / s, deg)
    cv = np.polynomial.chebyshev.chebvander((py - g.centre_y_px) / g.radius_px / s, deg)
    a = np.stack([cu[:, i] * cv[:, k] for i, k in pairs], axis=1)
    z = np.stack([zernike(j, rho, th) for j in modes], axis=1)
    sol, *_ = np.linalg.lstsq(a, z, rcond=None)
    err = float(np.abs(a @ sol - z).max())
    if err > 1e-8:  # pragma: no cover - a polynomial is fitted exactly
        raise RuntimeError(f"polynomial pattern fit failed (error {err:.2e})")
    tensor = np.zeros((deg + 1, deg + 1, len(modes)))
    for k, (i, m) in enumerate(pairs):
        tensor[i, m] = sol[k]
    cheb_u = np.polynomial.chebyshev.chebvander(u / s, deg).astype(np.float32)
    cheb_v = np.polynomial.chebyshev.chebvander(v / s, deg).astype(np.float32)
    yy, xx = np.mgrid[0:rows, 0:cols]
    x, y = g.pixel_to_pattern(xx, yy)
    outside_2d = np.hypot(x, y) >= 1.0
    bands = []
    for r0 in range(0, rows, _BAND_ROWS):
        r1 = min(r0 + _BAND_ROWS, rows)
        outside = outside_2d[r0:r1].ravel()
        ang = np.arctan2(y[r0:r1].ravel()[outside], x[r0:r1].ravel()[outside])
        f = (ang + np.pi) * (_RIM / (2 * np.pi))
        i0 = np.minimum(np.floor(f).astype(np.int64), _RIM - 1)
        w = (f - i0).astype(np.float32)
        for arr in (outside, i0, w):
            arr.setflags(write=False)
        bands.append((r0, r1, outside, i0, w))
    t = np.arange(_RIM + 1) * (2 * np.pi / _RIM) - np.pi
    rim = np.stack([zernike(j, np.ones_like(t), t) for j in modes], axis=1)
    for arr in (tensor, cheb_u, cheb_v, rim):
        arr.setflags(write=False)
    return (tensor, cheb_u, cheb_v, tuple(bands), rim)


# ------------------------------------------------------------------------------ microscope
def _stop_notifications(core: Any) -> None:
    """Stop MMCore's notification thread of ``core`` (its events no longer reach Python).

    MMCore delivers device events to Python from a C++ thread. One still delivering while the
    interpreter finalises is torn down by the interpreter inside a C++ ``catch (...)``, which
    aborts the process ("FATAL: exception not rethrown", exit code 134) after all work is
    done. Unregistering the callback joins that thread first.
    """
    import pymmcore

    try:
        pymmcore.CMMCore.registerCallback(core, None)
    except Exception:  # pragma: no cover - a core without a callback slot
        pass


def _stop_notifications_at_exit(core: Any) -> None:
    """Call :func:`_stop_notifications` on ``core`` at interpreter exit (if it still lives)."""
    import atexit
    import weakref

    ref = weakref.ref(core)

    def stop() -> None:
        c = ref()
        if c is not None:
            _stop_notifications(c)

    atexit.register(stop)


class Microscope:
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
        Zernike modes the pattern renderer starts with (grows on demand).

    Notes
    -----
    The SLM patterns are drawn with the SLM device's geometry properties (the calibration);
    on the simulated rig the bench's physical layout defaults to the same values.
    """

    def __init__(
        self,
        core: Any,
        *,
        cameras: str | Sequence[str] | None = None,
        slm: str | None = None,
        stack_size_px: int | None = None,
        axis_px: tuple[float, float] | dict[str, tuple[float, float]] | None = None,
        n_modes: int = 28,
    ) -> None:
        self.core = core
        self.slm = slm or core.getSLMDevice()
        if not self.slm:
            raise ValueError("the core has no SLM device; load a config with an SLM")
        self.bench = self._find_bench()
        self.cameras, self.multi_channel = self._find_cameras(cameras)
        if stack_size_px is not None and int(stack_size_px) < 1:
            raise ValueError(f"stack_size_px must be >= 1, got {stack_size_px}")
        self._stack_size = None if stack_size_px is None else int(stack_size_px)
        self._axis = self._axes(axis_px)
        self._n_modes = int(n_modes)
        self._renderer: _FastPatternRenderer | None = None
        self._owns_core = False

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
        _stop_notifications_at_exit(core)
        load_config(core, path, adapter_paths=adapter_paths)
        scope = cls(core, **kwargs)
        scope._owns_core = True
        scope.config_path = str(Path(path).resolve())
        return scope

    config_path: str | None = None

    def close(self) -> None:
        """Unload the devices of a core this microscope created (:meth:`from_config`)."""
        if self._owns_core:
            self.core.unloadAllDevices()
            _stop_notifications(self.core)
            self._owns_core = False

    def __enter__(self) -> Microscope:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _find_bench(self) -> str | None:
        core = self.core
        for label in core.getLoadedDevices():
            if label != "Core" and core.getDeviceName(label) == "SimulatedBenchDevice":
                return str(label)
        return None

    def _find_cameras(self, cameras: str | Sequence[str] | None) -> tuple[tuple[str, ...], bool]:
        core = self.core
        loaded = set(core.getLoadedDevicesOfType(DeviceType.Camera))
        if isinstance(cameras, str):
            cameras = [cameras]
        if cameras is None:
            current = core.getCameraDevice()
            if current and core.getNumberOfCameraChannels() > 1:
                return (current,), True
            sims = [c for c in loaded if core.hasProperty(c, "FocalPlaneOffset_rad")]
            if sims:
                sims.sort(key=lambda c: float(core.getProperty(c, "FocalPlaneOffset_rad")))
                return tuple(sims), False
            if current:
                return (current,), False
            raise ValueError("the core has no camera device; pass cameras=[...]")
        labels = tuple(str(c) for c in cameras)
        for c in labels:
            if c not in loaded:
                raise ValueError(f"{c!r} is not a loaded camera device (cameras: {sorted(loaded)})")
        if len(labels) == 1:
            with self._camera(labels[0]):
                return labels, core.getNumberOfCameraChannels() > 1
        return labels, False

    def _axes(self, axis_px: Any) -> dict[str, tuple[float, float]]:
        out = {}
        for label in self.cameras:
            if isinstance(axis_px, dict):
                xy = axis_px.get(label)
            else:
                xy = axis_px
            if xy is None:
                x, y, w, h = (int(v) for v in self.core.getROI(label))
                xy = (x + w / 2.0, y + h / 2.0)
            out[label] = (float(xy[0]), float(xy[1]))
        return out

    class _CameraSwitch:
        def __init__(self, core: Any, label: str) -> None:
            self.core, self.label = core, label
            self.previous = ""

        def __enter__(self) -> None:
            self.previous = self.core.getCameraDevice()
            if self.previous != self.label:
                self.core.setCameraDevice(self.label)

        def __exit__(self, *exc: object) -> None:
            if self.previous and self.core.getCameraDevice() != self.previous:
                self.core.setCameraDevice(self.previous)

    def _camera(self, label: str) -> Microscope._CameraSwitch:
        return Microscope._CameraSwitch(self.core, label)

    # ------------------------------------------------------------------ SLM
    @property
    def layout(self) -> SLMLayout:
        """The SLM calibration the patterns are drawn with (read from the SLM's properties)."""
        core = self.core
        width, height = int(core.getSLMWidth(self.slm)), int(core.getSLMHeight(self.slm))
        base = SLMLayout(width_px=width, height_px=height)
        if not core.hasProperty(self.slm, "ExcCentreX_px"):
            return base
        geometry: dict[str, dict[str, Any]] = {"exc": {}, "det": {}}
        for name, (half, fld) in GEOMETRY_PROPERTIES.items():
            value = core.getProperty(self.slm, name)
            if fld in ("flip_x",):
                value = bool(int(float(value)))
            elif fld == "grey_2pi":
                value = int(float(value))
            else:
                value = float(value)
            geometry[half][fld] = value
        return SLMLayout(
            width_px=width,
            height_px=height,
            exc=SLMGeometry(**geometry["exc"]),
            det=SLMGeometry(**geometry["det"]),
        )

    def _get_renderer(self, n_modes: int) -> _FastPatternRenderer:
        layout = self.layout
        r = self._renderer
        if r is None or r.layout != layout or r.n_modes < n_modes:
            r = _FastPatternRenderer(layout, max(n_modes, self._n_modes))
            self._renderer = r
        return r

    def frame(self, exc_rad: Any, det_rad: Any) -> np.ndarray:
        """The SLM frame (uint8, ``(height, width)``) for (exc, det) coefficients (radians).

        Drawn with the SLM device's current geometry properties; ``None`` for a flat half.
        """
        sizes = [np.size(c) for c in (exc_rad, det_rad) if c is not None]
        return self._get_renderer(max(sizes, default=2)).frame(exc_rad, det_rad)

    def display(self, exc_rad: Any, det_rad: Any) -> None:
        """Show excitation and detection coefficients (``(J,)``, radians) and wait until settled.

        Parameters
        ----------
        exc_rad, det_rad
            Zernike coefficients (Noll ``Z_1 .. Z_J``, radians) of the left (excitation) and
            right (detection) SLM halves; ``None`` for a flat half.
        """
        self.display_frame(self.frame(exc_rad, det_rad))

    def display_frame(self, frame: np.ndarray) -> None:
        """Show a uint8 SLM frame and return once the SLM has settled.

        Raises
        ------
        ValueError
            For a frame of the wrong shape or dtype (pymmcore-plus would cast a float frame to
            uint8 silently).
        """
        core = self.core
        f = check_slm_frame(frame, (core.getSLMHeight(self.slm), core.getSLMWidth(self.slm)))
        core.setSLMImage(self.slm, f)
        core.displaySLMImage(self.slm)
        self.wait_for_slm()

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
                for i in range(n):
                    try:
                        img = core.getImage(i)
                    except Exception as e:
                        raise CameraError(core.getCameraChannelName(i), str(e)) from e
                    yield label, img
            return
        previous = core.getCameraDevice()
        try:
            for label in self.cameras:
                if core.getCameraDevice() != label:
                    core.setCameraDevice(label)
                try:
                    core.snapImage()
                    img = core.getImage()
                except Exception as e:
                    raise CameraError(label, str(e)) from e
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
        """
        pairs = iter(coefficients)
        first = next(pairs, None)
        if first is None:
            return
        core = self.core
        shape = (core.getSLMHeight(self.slm), core.getSLMWidth(self.slm))
        sizes = [np.size(c) for c in first if c is not None]
        renderer = self._get_renderer(max(sizes, default=2))

        def draw(pair: Any) -> np.ndarray:
            exc, det = pair
            need = max([np.size(c) for c in (exc, det) if c is not None], default=2)
            if need > renderer.n_modes:
                raise ValueError(
                    f"coefficients have {need} modes, the first pair had {renderer.n_modes}"
                )
            return renderer.frame(exc, det)

        with ThreadPoolExecutor(max_workers=1) as pool:
            pending: Future[np.ndarray] | None = pool.submit(draw, first)
            while pending is not None:
                frame = check_slm_frame(pending.result(), shape)
                core.setSLMImage(self.slm, frame)
                core.displaySLMImage(self.slm)
                nxt = next(pairs, None)
                pending = None if nxt is None else pool.submit(draw, nxt)
                self.wait_for_slm()
                yield self.snap_stack()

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
            "bench": self.bench,
            "stack_shape": list(self.stack_shape),
            "axis_px": {k: list(v) for k, v in self._axis.items()},
            "slm_layout": asdict(self.layout),
        }


# ------------------------------------------------------------------------------ MDA engine
class StackMDAEngine(MDAEngine):
    """pymmcore-plus ``MDAEngine`` for focus stacks: waits for the SLM, snaps every plane.

    The stock engine displays an event's SLM image and snaps immediately (no settle wait), and
    snaps only the current camera. This engine displays, waits until the SLM has settled
    (:meth:`Microscope.wait_for_slm`), then snaps each of the microscope's cameras (or the
    channels of its multi-channel camera), yielding one frame per plane with index ``"cam"``
    (as pymmcore-plus does for Multi Camera). Frames are full camera images. The yielded events
    drop ``slm_image`` (2.2 MB per frame in metadata); ``metadata["reflao"]`` keeps the
    coefficients. A camera error raises :class:`CameraError` (the stock engine only logs it).
    """

    def __init__(self, microscope: Microscope, **kwargs: Any) -> None:
        super().__init__(microscope.core, **kwargs)
        self.microscope = microscope

    def exec_single_event(self, event: useq.MDAEvent) -> Iterator[Any]:
        """Display the event's SLM image, wait for it to settle, snap every plane."""
        scope = self.microscope
        core = self.mmcore
        if event.slm_image is not None:
            core.displaySLMImage(event.slm_image.device or core.getSLMDevice())
            scope.wait_for_slm()
            event = event.model_copy(update={"slm_image": None})
        t0 = event.metadata.get("runner_t0") or time.perf_counter()
        frames = list(scope.snap_frames())
        elapsed_ms = (time.perf_counter() - t0) * 1000
        for k, (label, img) in enumerate(frames):
            sub = event
            if len(frames) > 1:
                sub = event.model_copy(update={"index": {**event.index, "cam": k}})
            device = core.getPhysicalCameraDevice(k) if scope.multi_channel else label
            meta = self.get_frame_metadata(sub, runner_time_ms=elapsed_ms, camera_device=device)
            yield img, sub, meta


def from_config(path: str | Path, **kwargs: Any) -> Microscope:
    """A :class:`Microscope` on a fresh core loaded from ``path``.

    See :meth:`Microscope.from_config` (``kwargs``: ``adapter_paths`` and the
    :class:`Microscope` options).
    """
    return Microscope.from_config(path, **kwargs)
