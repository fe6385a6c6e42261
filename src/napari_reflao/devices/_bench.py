"""The simulated bench: camera images rendered from the SLM pixels actually displayed.

A :class:`SimulatedBench` is plain Python (no Micro-Manager inside). It holds what a real bench
*is*: the optics (:class:`~napari_reflao.optics.OpticalParams`), the bench's **true**
imperfections (where each SLM half's pattern lands on the objective pupil, how far the
excitation SLM sits from the conjugate plane), the camera model, the sample, the physical
:class:`~napari_reflao.slm.SLMLayout` (where the objective pupil lies on the SLM pixels), a noise
generator, and the history of SLM frames (previous frame, current frame, display time).

Rendering never sees coefficients. Each camera image comes from the displayed uint8 frame:

1. each SLM half is sampled, by bilinear interpolation of its complex reflectance
   (:func:`~napari_reflao.slm.half_field_at`), at the points of the forward model's grids mapped
   through the half's true registration (``reg.to_slm``): excitation on
   :attr:`ForwardModel.exc_slm_coords`, detection on :attr:`ForwardModel.pupil_coords`;
2. the fields go through a :class:`~napari_reflao.optics.ForwardModel` whose imperfections have
   *identity* registrations (they are in the sampling already) but the true off-conjugate
   offset, with :meth:`~napari_reflao.optics.ForwardModel.intensity_stack_from_fields`;
3. all camera planes come out of one forward call, cached per (frame version, configuration
   version, settle bucket), so three cameras snapped in turn cost one render.

Hence ``ForwardModel(params, true_imperfections).intensity_stack(c_exc, c_det)`` equals the
bench's rendering of ``PatternRenderer(layout).frame(c_exc, c_det)`` to within the 8-bit phase
quantisation of the frame (``+/- pi / 256`` rad per SLM pixel).

**Liquid-crystal settling.** A newly displayed pattern takes ``settle_ms`` to form. A snap
``t`` after the display, inside that window, sees each SLM pixel's phase moved from the old
value along the *wrapped* difference by the fraction ``w = (t - t_display) / settle_ms``
(a linear ramp; real nematic LCs relax roughly exponentially, which only changes the shape of
the ramp). The blend is evaluated at the sampled pixels, with ``w`` quantised to 1/32 so that
snaps close in time share one render. A frame displayed before the previous one settled starts
its transition from the previous *target* pattern (the partial state is not tracked).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Generic, TypeVar, overload

import numpy as np

from napari_reflao._blas import one_blas_thread
from napari_reflao._util import check_float
from napari_reflao.devices._slm_sampler import _HalfSampler
from napari_reflao.optics import (
    BeadField,
    CameraModel,
    ForwardModel,
    Imperfections,
    OpticalParams,
    Registration,
    Sample,
    scanned_two_photon_image,
)
from napari_reflao.slm import SLMLayout, check_frame

if TYPE_CHECKING:
    from collections.abc import Callable

__all__ = ["SimulatedBench"]

_T = TypeVar("_T")

_SETTLE_BUCKETS = 32  # the settle fraction w is quantised to 1/32 for caching
_DARK_POOL = 4  # pre-drawn dark frames per sensor shape (see SimulatedBench.sensor_image)
_RENDERS_KEPT = 4  # renders per cache (frame, configuration, settle bucket), oldest dropped


def _cached(
    cache: OrderedDict[tuple[int, int, int], np.ndarray],
    key: tuple[int, int, int],
    render: Callable[[], np.ndarray],
) -> np.ndarray:
    """The render of ``key`` from ``cache``, or ``render()`` made read-only and kept."""
    hit = cache.get(key)
    if hit is not None:
        return hit
    out = render()
    out.setflags(write=False)
    cache[key] = out
    while len(cache) > _RENDERS_KEPT:
        cache.popitem(last=False)
    return out


class _Setting(Generic[_T]):
    """A bench setting: read as is; set under the lock, then drop what was rendered with it.

    ``model``: the forward model depends on it too (optics, imperfections); ``dark``: only the
    pre-drawn dark frames do (the camera model). The value lives in ``_<name>``.
    """

    def __init__(self, doc: str, *, model: bool = False, dark: bool = False) -> None:
        self.__doc__ = doc
        self._model = model
        self._dark = dark

    def __set_name__(self, owner: type, name: str) -> None:
        self._attr = f"_{name}"

    @overload
    def __get__(self, bench: None, owner: type) -> _Setting[_T]: ...
    @overload
    def __get__(self, bench: SimulatedBench, owner: type) -> _T: ...
    def __get__(self, bench: SimulatedBench | None, owner: type) -> _T | _Setting[_T]:
        if bench is None:
            return self
        return getattr(bench, self._attr)  # type: ignore[no-any-return]

    def __set__(self, bench: SimulatedBench, value: _T) -> None:
        with bench._lock:
            setattr(bench, self._attr, value)
            if self._dark:
                bench._dark.clear()
            else:
                bench._invalidate(model=self._model)


class SimulatedBench:
    """A simulated reflected-light AO bench that renders camera images from SLM frames.

    Parameters
    ----------
    params
        Optics and camera sampling (default :class:`OpticalParams`: N = 128, 192 x 192
        planes at Z4 = -2, 0, +2 rad).
    imperfections
        The bench's **true** imperfections (default :meth:`Imperfections.typical`).
    camera
        Noise, exposure and digitisation (default :class:`CameraModel`: auto-exposure, noise).
    sample
        The sample (default: a mirror at focus, no aberration); see :func:`bench_sample`.
    layout
        Where the objective pupil physically lies on the SLM (default :class:`SLMLayout`,
        1920 x 1152). This is the *truth*; an SLM device's geometry properties are the
        calibration an acquisition draws with. Both default to ``SLMLayout()``.
    settle_ms
        Liquid-crystal response time (milliseconds, >= 0).
    seed
        Seed of the noise generator.
    precision
        ``"single"`` (fast, default) or ``"double"`` (the numpy reference) for the forward model.
    prerender
        Render the settled stack as soon as a frame is displayed (inside the settle window,
        which a real SLM spends settling anyway), so a snap after settling finds it ready.

    Notes
    -----
    Times are ``time.perf_counter()`` seconds (``now_s``); ``None`` means "now". All methods
    are thread-safe (one lock). The flat frame (all grey 0) is displayed at construction.
    """

    def __init__(
        self,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        camera: CameraModel | None = None,
        sample: Sample | None = None,
        layout: SLMLayout | None = None,
        *,
        settle_ms: float = 10.0,
        seed: int | None = None,
        precision: str = "single",
        prerender: bool = True,
    ) -> None:
        self._lock = threading.RLock()
        self._params = params if params is not None else OpticalParams()
        self._imperfections = (
            imperfections if imperfections is not None else Imperfections.typical()
        )
        self._camera = camera if camera is not None else CameraModel()
        self._sample = sample if sample is not None else Sample()
        self._layout = layout if layout is not None else SLMLayout()
        if precision not in ("single", "double"):
            raise ValueError(f"precision must be 'single' or 'double', got {precision!r}")
        self._precision = precision
        self.prerender = bool(prerender)
        self.manual_exposure = False
        self.brightness_counts_per_ms = 24.0
        self._settle_ms = 0.0
        self.settle_ms = settle_ms
        self.rng = np.random.default_rng(seed)
        flat = np.zeros(self._layout.shape, dtype=np.uint8)
        self._previous = flat
        self._current = flat
        self._display_s = -math.inf
        self._frame_version = 0
        self._config_version = 0
        self._model: ForwardModel | None = None
        self._samplers: tuple[_HalfSampler, _HalfSampler] | None = None
        self._cache: OrderedDict[tuple[int, int, int], np.ndarray] = OrderedDict()
        self._dark: dict[tuple[Any, ...], np.ndarray] = {}
        self._beads: BeadField | None = None
        self._bead_map: np.ndarray | None = None
        self._tp_cache: OrderedDict[tuple[int, int, int], np.ndarray] = OrderedDict()
        self._camera_planes: tuple[tuple[float, float, float, float], ...] = ()

    # ------------------------------------------------------------------ configuration
    params: _Setting[OpticalParams] = _Setting("Optics and camera sampling.", model=True)
    imperfections: _Setting[Imperfections] = _Setting(
        "The bench's true imperfections (registrations of the halves, off-conjugate offset).",
        model=True,
    )
    camera: _Setting[CameraModel] = _Setting("Camera noise / exposure / digitisation model.",
                                            dark=True)
    sample: _Setting[Sample] = _Setting("The sample below the objective.")
    camera_planes: _Setting[tuple[tuple[float, float, float, float], ...]] = _Setting(
        "Where each camera truly is: ``(nominal_rad, true_rad, shift_x_px, shift_y_px)`` per "
        "plane; a camera asked for its nominal defocus sees the true one, shifted (a rig "
        "profile's planes). ``()``: every camera at its nominal plane, centred.",
        model=True,
    )

    @property
    def beads(self) -> BeadField | None:
        """The fluorescent beads in the focal plane (``None``: nothing fluoresces).

        What the two-photon detector images (:meth:`two_photon_frame`); the reflected-light
        cameras do not see them (their reflection is outshone by the mirror's, see
        :func:`bench_sample`).
        """
        return self._beads

    @beads.setter
    def beads(self, value: BeadField | None) -> None:
        if value is not None and not isinstance(value, BeadField):
            raise TypeError(f"beads must be a BeadField or None, got {type(value).__name__}")
        with self._lock:
            if value != self._beads:
                self._beads = value
                self._bead_map = None

    @property
    def layout(self) -> SLMLayout:
        """Physical SLM layout (size; where the objective pupil lies on each half)."""
        return self._layout

    @layout.setter
    def layout(self, value: SLMLayout) -> None:
        with self._lock:
            if value.shape != self._layout.shape:
                flat = np.zeros(value.shape, dtype=np.uint8)
                self._previous = self._current = flat
                self._frame_version += 1
            self._layout = value
            self._samplers = None
            self._invalidate(model=False)

    @property
    def settle_ms(self) -> float:
        """Liquid-crystal response time, milliseconds."""
        return self._settle_ms

    @settle_ms.setter
    def settle_ms(self, value: float) -> None:
        v = check_float(value, "settle_ms", ge=0)
        with self._lock:
            self._settle_ms = v

    @property
    def config_version(self) -> int:
        """Counter of configuration changes (optics, imperfections, sample, layout)."""
        return self._config_version

    @property
    def defocus_planes_rad(self) -> tuple[float, ...]:
        """Camera planes rendered (Z4 coefficients, radians), in stack order."""
        return self._params.defocus_planes_rad

    def reseed(self, seed: int | None) -> None:
        """Restart the noise generator from ``seed`` (integer, or ``None`` for fresh entropy)."""
        with self._lock:
            self.rng = np.random.default_rng(seed)

    def _invalidate(self, *, model: bool) -> None:
        self._config_version += 1
        self._cache.clear()
        self._tp_cache.clear()
        self._bead_map = None  # its lattice follows the pupil grid
        if model:
            self._model = None
            self._samplers = None
            self._dark.clear()

    @property
    def model(self) -> ForwardModel:
        """The forward model the bench renders with (identity registrations, true offset)."""
        with self._lock:
            if self._model is None:
                imp = replace(  # the samplers read the halves' pixels (windows included)
                    self._imperfections,
                    exc_registration=Registration(),
                    det_registration=Registration(),
                    exc_window=None,
                    det_window=None,
                )
                self._model = ForwardModel(self._true_params(), imp, n_modes=1,
                                           precision=self._precision)
                self._samplers = None
            return self._model

    def _true_params(self) -> OpticalParams:
        """The optics with each camera at its true plane (:attr:`camera_planes`)."""
        if not self._camera_planes:
            return self._params
        truth = {round(n, 9): (t, (sx, sy)) for n, t, sx, sy in self._camera_planes}
        planes, shifts = [], []
        for d in self._params.defocus_planes_rad:
            t, sh = truth.get(round(d, 9), (d, (0.0, 0.0)))
            planes.append(t)
            shifts.append(sh)
        return self._params.with_(defocus_planes_rad=tuple(planes), camera_shifts_px=tuple(shifts))

    @property
    def true_imperfections(self) -> Imperfections:
        """:attr:`imperfections` with each SLM half ending where the layout's pixels do.

        What a coefficient-driven model of this bench needs
        (:attr:`Imperfections.exc_window`): the bench reads each half's pixels, and beyond
        them a flat SLM (the layout's pixels are the bench's: windows set in
        :attr:`imperfections` are replaced).
        """
        lay = self._layout
        return replace(self._imperfections, exc_window=lay.pupil_window("exc"),
                       det_window=lay.pupil_window("det"))

    def reference_model(self, n_modes: int = 28, precision: str = "double") -> ForwardModel:
        """A coefficient-driven :class:`ForwardModel` of the same bench (true imperfections).

        What direct simulation of this bench uses; its ``intensity_stack(c_exc, c_det,
        bench.sample)`` matches the bench's rendering of the corresponding SLM frame
        (:attr:`true_imperfections`: the halves end where their pixels do).
        """
        return ForwardModel(self._true_params(), self.true_imperfections, n_modes,
                            precision=precision)

    def _get_samplers(self) -> tuple[_HalfSampler, _HalfSampler]:
        if self._samplers is None:
            m = self.model
            imp = self._imperfections
            xe, ye = np.meshgrid(m.exc_slm_coords, m.exc_slm_coords)
            xd, yd = np.meshgrid(m.pupil_coords, m.pupil_coords)
            self._samplers = (
                _HalfSampler(self._layout, "exc", *imp.exc_registration.to_slm(xe, ye)),
                _HalfSampler(self._layout, "det", *imp.det_registration.to_slm(xd, yd)),
            )
        return self._samplers

    def plane_index(self, defocus_rad: float) -> int:
        """Index of the camera plane at ``defocus_rad`` (Z4, radians) in the rendered stack.

        A plane the bench does not render yet is appended to
        :attr:`OpticalParams.defocus_planes_rad` (one model rebuild); planes are never removed.
        """
        d = float(defocus_rad)
        if not math.isfinite(d):
            raise ValueError(f"defocus_rad must be finite, got {defocus_rad!r}")
        with self._lock:
            planes = self._params.defocus_planes_rad
            for k, p in enumerate(planes):
                if abs(p - d) < 1e-9:
                    return k
            self.params = self._params.with_(defocus_planes_rad=(*planes, d))
            return len(planes)

    # ------------------------------------------------------------------ SLM history
    def display(self, frame: np.ndarray, now_s: float | None = None) -> None:
        """The SLM starts showing ``frame`` (uint8, the layout's ``(height, width)``) at ``now_s``.

        Showing the frame already displayed changes nothing (no new transition).
        """
        f = check_frame(frame, self._layout.shape)
        now = time.perf_counter() if now_s is None else float(now_s)
        with self._lock:
            if f is self._current or np.array_equal(f, self._current):
                return
            if f.flags.writeable or f.base is not None:
                f = f.copy()  # keep a private copy (a read-only array we own is kept as is)
                f.setflags(write=False)
            self._previous = self._current
            self._current = f
            self._display_s = now
            self._frame_version += 1
            self._cache.clear()
            self._tp_cache.clear()
            if self.prerender:
                try:
                    self._intensity_for(self._frame_version, _SETTLE_BUCKETS, 1.0)
                except Exception:  # e.g. a sample too strong for N: the snap will say so
                    pass

    @property
    def frame(self) -> np.ndarray:
        """The frame displayed now (read-only uint8)."""
        return self._current

    @property
    def previous_frame(self) -> np.ndarray:
        """The frame displayed before :attr:`frame`."""
        return self._previous

    @property
    def display_time_s(self) -> float:
        """``time.perf_counter()`` seconds at which :attr:`frame` was displayed."""
        return self._display_s

    @property
    def frame_version(self) -> int:
        """Counter of displayed frames (changes whenever a different frame is displayed)."""
        return self._frame_version

    def settle_fraction(self, now_s: float | None = None) -> float:
        """Settled fraction ``w = (t - t_display) / settle_ms``, in [0, 1]."""
        now = time.perf_counter() if now_s is None else float(now_s)
        if self._settle_ms == 0:
            return 1.0
        return float(min(max((now - self._display_s) * 1e3 / self._settle_ms, 0.0), 1.0))

    def is_settled(self, now_s: float | None = None) -> bool:
        """Whether the displayed pattern has settled at ``now_s`` (seconds)."""
        return self.settle_fraction(now_s) >= 1.0

    # ------------------------------------------------------------------ rendering
    def slm_fields(self, now_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """SLM reflectances on the model's grids: excitation ``(S, S)``, detection ``(N, N)``.

        Inside the settle window, the blend of the previous and the current frame.
        """
        with self._lock:
            w = self.settle_fraction(now_s)
            return self._fields(self._bucket_weight(self._bucket(w)))

    @staticmethod
    def _bucket(w: float) -> int:
        return _SETTLE_BUCKETS if w >= 1.0 else int(w * _SETTLE_BUCKETS)

    @staticmethod
    def _bucket_weight(bucket: int) -> float:
        return bucket / _SETTLE_BUCKETS

    def _fields(self, w: float) -> tuple[np.ndarray, np.ndarray]:
        exc, det = self._get_samplers()
        if w >= 1.0:
            return exc.field(self._current), det.field(self._current)
        return (
            exc.blended_field(self._previous, self._current, w),
            det.blended_field(self._previous, self._current, w),
        )

    def _intensity_for(self, version: int, bucket: int, w: float) -> np.ndarray:
        def render() -> np.ndarray:
            m = self.model
            exc, det = self._fields(w)
            with one_blas_thread():  # one stack: small products (see napari_reflao._blas)
                stack: np.ndarray = m.to_numpy(
                    m.intensity_stack_from_fields(exc, det, self._sample)
                )[0]
            return stack

        return _cached(self._cache, (version, self._config_version, bucket), render)

    def intensity(self, now_s: float | None = None) -> np.ndarray:
        """Normalised camera intensities ``(P, M, M)`` of the displayed frame at ``now_s``.

        One forward call renders every plane; cached per (frame version, configuration version,
        settle bucket). The array is read-only.
        """
        with self._lock:
            bucket = self._bucket(self.settle_fraction(now_s))
            return self._intensity_for(self._frame_version, bucket, self._bucket_weight(bucket))

    def auto_scale(self, intensity: np.ndarray) -> float:
        """Auto-exposure scale (counts per unit intensity) of a stack: brightest pixel -> level.

        All planes together, as :meth:`ForwardModel.render` does.
        """
        peak = float(np.max(intensity))
        return float(self._camera.auto_level_counts / (peak + 1e-30))

    def camera_scale(self, exposure_ms: float) -> float | None:
        """Counts per unit intensity of a camera exposing ``exposure_ms``; ``None`` under auto.

        With :attr:`manual_exposure` off (the default) every stack is auto-exposed
        (:meth:`auto_scale`) and a camera's exposure does not matter; on, the counts are
        ``intensity * brightness_counts_per_ms * exposure_ms``.
        """
        if not self.manual_exposure:
            return None
        return float(self.brightness_counts_per_ms) * float(exposure_ms)

    def stack(self, now_s: float | None = None) -> np.ndarray:
        """8-bit focus stack ``(P, M, M)`` of the displayed frame, with :attr:`camera` and noise."""
        with self._lock:
            intensity = self.intensity(now_s)
            return self.model.to_numpy(self.model.render(intensity, self._camera, self.rng))

    def plane_image(
        self,
        plane: int,
        *,
        scale: float | None = None,
        gain: float = 1.0,
        now_s: float | None = None,
    ) -> np.ndarray:
        """One camera plane ``(M, M)`` uint8 of the displayed frame.

        Parameters
        ----------
        plane
            Index into :attr:`defocus_planes_rad` (see :meth:`plane_index`).
        scale
            Counts per unit of normalised intensity; ``None`` follows :attr:`camera`
            (auto-exposure over the whole stack, or its fixed ``exposure``).
        gain
            Camera gain (dimensionless): multiplies the counts and divides the photoelectrons
            per count (so shot noise grows with it).
        now_s
            Time of the snap (seconds, ``time.perf_counter``).
        """
        with self._lock:
            intensity = self.intensity(now_s)
            if not 0 <= plane < intensity.shape[0]:
                raise IndexError(f"plane {plane} out of range for {intensity.shape[0]} planes")
            cam = self._camera
            if scale is None:
                scale = self.auto_scale(intensity) if cam.exposure is None else cam.exposure
            g = check_float(gain, "gain", gt=0)
            model_cam = replace(
                cam, exposure=float(scale) * g, photons_per_count=cam.photons_per_count / g
            )
            m = self.model
            img: np.ndarray = m.to_numpy(
                m.render(intensity[plane : plane + 1], model_cam, self.rng)
            )[0]
            return img

    def dark_frame(self, shape: tuple[int, int], gain: float = 1.0) -> np.ndarray:
        """A dark sensor frame (background and read noise, uint8) of ``shape`` (rows, cols).

        Drawn from a small pool of pre-computed frames (``4``) per shape and gain: pixels
        outside the rendered crop are statistically dark, but not independent between frames
        (drawing 300 k fresh normals per camera and snap would cost more than the optics).
        """
        with self._lock:
            key = (tuple(shape), float(gain), self._camera)
            pool = self._dark.get(key)
            if pool is None:
                cam = replace(self._camera, exposure=1.0)
                zeros = np.zeros((_DARK_POOL, 1, *shape), dtype=np.float32)
                m = self.model
                pool = m.to_numpy(m.render(zeros, cam, self.rng))[:, 0]
                self._dark[key] = pool
            frame: np.ndarray = pool[int(self.rng.integers(len(pool)))]
            return frame

    def sensor_image(
        self,
        plane: int,
        sensor_shape: tuple[int, int] = (480, 640),
        *,
        scale: float | None = None,
        gain: float = 1.0,
        now_s: float | None = None,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """A full camera frame: the rendered plane at the sensor centre, dark noise around it.

        Parameters
        ----------
        plane, scale, gain, now_s
            As :meth:`plane_image`.
        sensor_shape
            Sensor ``(rows, cols)`` in pixels (640 x 480 for the rig's Basler acA640-750um).
        out
            Optional uint8 buffer of ``sensor_shape`` to fill.

        Returns
        -------
        ndarray (rows, cols) uint8
            The optical axis lies between the four centre pixels (``rows / 2``, ``cols / 2``).
        """
        rows, cols = (int(s) for s in sensor_shape)
        img = self.plane_image(plane, scale=scale, gain=gain, now_s=now_s)
        m = img.shape[0]
        if rows < m or cols < m or (rows - m) % 2 or (cols - m) % 2:
            raise ValueError(
                f"sensor {cols} x {rows} cannot hold the {m} x {m} plane centred "
                "(needs at least that size and even margins)"
            )
        if out is None:
            out = np.empty((rows, cols), dtype=np.uint8)
        out[...] = self.dark_frame((rows, cols), gain)
        r0, c0 = (rows - m) // 2, (cols - m) // 2
        out[r0 : r0 + m, c0 : c0 + m] = img
        return out

    # ------------------------------------------------------------------ two-photon detector
    @property
    def two_photon_shape(self) -> tuple[int, int]:
        """Shape ``(2N, 2N)`` of a two-photon frame: one focal period at ``lambda / 4 NA``."""
        size = 2 * int(self._params.pupil_size_px)
        return (size, size)

    def two_photon_intensity(self, now_s: float | None = None) -> np.ndarray:
        """Excitation intensity at the bead plane of the displayed frame, ``(2N, 2N)`` float32.

        From the excitation half's pixels (settle blend included) through the bench's true
        optics and the sample (layer, excitation-pass phase, reflector offset ``mirror_z_um``:
        the beads lie on the reflector), on the full-period focal grid, relative to the
        diffraction-limited peak. Cached per (frame version, configuration version, settle
        bucket); read-only.
        """
        with self._lock:
            bucket = self._bucket(self.settle_fraction(now_s))

            def render() -> np.ndarray:
                m = self.model
                exc, _ = self._get_samplers()
                w = self._bucket_weight(bucket)
                field = exc.field(self._current) if w >= 1.0 else exc.blended_field(
                    self._previous, self._current, w)
                with one_blas_thread():  # one frame: small products (see napari_reflao._blas)
                    e = m.to_numpy(m.excitation_field_from_field(field, self._sample))[0]
                intensity: np.ndarray = (e.real**2 + e.imag**2).astype(np.float32)
                return intensity

            key = (self._frame_version, self._config_version, bucket)
            return _cached(self._tp_cache, key, render)

    def two_photon_expected(self, now_s: float | None = None) -> np.ndarray:
        """Expected two-photon frame per unit brightness, ``(2N, 2N)`` float64.

        :func:`~napari_reflao.optics.scanned_two_photon_image` of :attr:`beads` under
        :meth:`two_photon_intensity`, divided by the diffraction-limited ``sum I_0^2``: one
        bead under a diffraction-limited focus sums to 1, and the frame sums to
        ``K * T`` (``K`` beads, ``T`` the two-photon signal of a plane). Zeros without beads.
        """
        from napari_reflao.optics.metrics import _ideal_two_photon_sum

        with self._lock:
            if self._beads is None:
                return np.zeros(self.two_photon_shape)
            if self._bead_map is None:
                self._bead_map = self._beads.map(self._params)
            image = scanned_two_photon_image(self.two_photon_intensity(now_s), self._bead_map)
            return image / _ideal_two_photon_sum(self._params)

    def two_photon_frame(
        self,
        photons_per_bead: float,
        *,
        dark_counts_per_px: float = 0.0,
        now_s: float | None = None,
    ) -> np.ndarray:
        """A photon-counting two-photon frame ``(2N, 2N)`` uint16 of the displayed frame.

        Parameters
        ----------
        photons_per_bead
            Detected photons per frame from one bead under a diffraction-limited focus
            (brightness x frame time); an aberrated bead gives its two-photon signal times this.
        dark_counts_per_px
            Mean dark counts (PMT dark current, stray light) per pixel and frame.
        now_s
            Time of the frame (seconds, ``time.perf_counter``).

        Returns
        -------
        ndarray uint16
            Poisson counts (shot noise) when :attr:`camera` has noise on, else the expected
            counts rounded; clipped at 65535.
        """
        p = float(photons_per_bead)
        d = float(dark_counts_per_px)
        if not (math.isfinite(p) and p >= 0):
            raise ValueError(f"photons_per_bead must be a finite number >= 0, got {p!r}")
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"dark_counts_per_px must be a finite number >= 0, got {d!r}")
        with self._lock:
            mean = self.two_photon_expected(now_s) * p + d
            counts = self.rng.poisson(mean) if self._camera.noise else np.rint(mean)
            return np.minimum(counts, 65535).astype(np.uint16)

    def describe(self) -> dict[str, Any]:
        """Plain-data summary (optics, true imperfections, camera, sample, settle time)."""
        from dataclasses import asdict

        from napari_reflao.optics.parameters import optical_params_plain

        def plain(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [plain(x) for x in v]
            return v

        return {
            "params": plain(optical_params_plain(self._params)),
            "imperfections": plain(self._imperfections.to_plain()),
            "camera": plain(asdict(self._camera)),
            "sample": plain(asdict(self._sample)),
            "layout": plain(asdict(self._layout)),
            "settle_ms": self._settle_ms,
            "beads": None if self._beads is None else plain(asdict(self._beads)),
        }
