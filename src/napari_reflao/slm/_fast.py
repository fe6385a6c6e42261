"""SLM frames in a few milliseconds: the pattern as a low-rank polynomial product plus a rim table.

:class:`FastPatternRenderer` draws what :class:`~napari_reflao.slm.PatternRenderer` draws (to
within one grey level on ~1e-4 of the pixels), fast enough for an acquisition that shows a new
pattern every settle window: per-geometry constants (:func:`_half_plan`) are built once and
shared, the two halves are drawn on two threads (:func:`_frame_pool`), and a half shown a moment
ago is copied instead of drawn.

Any number of modes: the Chebyshev coefficients of a degree-``n`` Zernike on the pupil grow
about 3.5x per degree (~6e2 at n = 6, 28 modes; ~1e6 at n = 13, 100 modes), so float32 products
cancel beyond about degree 10 (66 modes): a half whose rounding bound exceeds
:data:`_FLOAT32_MAX_ERROR_GREY` is drawn in float64 (as fast, to the eye). Where even the
float64 fit is not exact (beyond ~230 modes) the half falls back to the reference basis of
:class:`~napari_reflao.slm.PatternRenderer` (``4 (J - 1)`` bytes per pixel and half: 1.3 GB
and ~0.6 s a frame at 300 modes): slower, never wrong.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao._blas import one_blas_thread
from napari_reflao.optics.zernike import noll_to_nm, zernike
from napari_reflao.slm._render import PatternRenderer

if TYPE_CHECKING:
    from napari_reflao.slm._layout import SLMGeometry, SLMLayout

_RIM = 1 << 14  # rim-angle table size of FastPatternRenderer
_RECENT_HALVES = 2  # halves kept per side: a fixed half, or the last two of a revert
_BAND_ROWS = 192  # rows drawn at a time: 192 x 960 float32 = 737 kB, inside a core's L2
# float32 rounding of the polynomial product, grey levels per radian of coefficient, above which a
# half is drawn in float64 (on the default geometry: degree 10, 66 modes: 0.28; degree 11: 0.53)
_FLOAT32_MAX_ERROR_GREY = 0.4
# fit residual (grey levels per radian of coefficient) above which the polynomial form is not
# used at all: the half is drawn from the reference basis
_FIT_MAX_ERROR_GREY = 1e-3


class FastPatternRenderer(PatternRenderer):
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

    Many modes: beyond degree ~10 (66 modes) the product is drawn in float64, and where the
    polynomial fit itself is not exact (beyond ~230 modes) the half is drawn from the cached
    reference basis of :class:`PatternRenderer`: any number of modes gives the reference frame
    to within one grey level.
    """

    def __init__(self, layout: SLMLayout | None = None, n_modes: int = 28) -> None:
        super().__init__(layout, n_modes)
        self._plans: dict[str, tuple[Any, ...] | None] = {}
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

    def _plan(self, half: str) -> tuple[Any, ...] | None:
        """The half's polynomial constants, or ``None``: draw it from the reference basis."""
        if half not in self._plans:
            geometry = self.layout.geometry(half)
            self._plans[half] = _half_plan(geometry, self.layout.half_shape, self.n_modes)
        return self._plans[half]

    def _prepare(self, half: str) -> None:
        """Build what drawing ``half`` needs (on the caller's thread, not the worker's)."""
        if self._plan(half) is None:
            self._half_basis(half)

    def _coefficients(self, half: str, c: Any) -> np.ndarray:
        """Checked coefficients of one half -> modes ``Z_2 .. Z_J`` in grey levels."""
        return self._modes(half, c) * (self.layout.geometry(half).grey_2pi / (2 * np.pi))

    def _draw_half(self, frame: np.ndarray, half: str, coef: np.ndarray) -> None:
        """Write one half's grey levels (``coef`` from :meth:`_coefficients`) into ``frame``.

        Band by band (:data:`_BAND_ROWS` rows): each band's float work stays in the core's cache
        from the polynomial product to the 8-bit write.
        """
        lay = self.layout
        grey_2pi = lay.geometry(half).grey_2pi
        out = frame[:, lay.window(half)]
        plan = self._plan(half)
        if plan is None:  # no exact polynomial form: the reference basis (PatternRenderer)
            levels = (coef.astype(np.float32) @ self._half_basis(half)).reshape(lay.half_shape)
            levels = np.rint(levels).astype(np.int32)
            out[:] = levels if grey_2pi == 256 else np.remainder(levels, grey_2pi)
            return
        tensor, cheb_u, cheb_v, bands, rim = plan
        dtype = cheb_u.dtype  # float32, or float64 where float32 would cancel
        p = (tensor @ coef).astype(dtype)  # p[a, b] of T_a(u) T_b(v), grey levels
        right = p.T @ cheb_u.T  # (deg + 1, cols)
        t = rim @ coef
        t0 = t[:-1].astype(dtype)
        dt = np.diff(t).astype(dtype)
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
                self._prepare(half)  # built here, not on the worker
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
def _half_plan(g: SLMGeometry, half_shape: tuple[int, int], n_modes: int) -> tuple[Any, ...] | None:
    """Constants of one SLM half for :class:`FastPatternRenderer` (4 kept, shared).

    ``None`` where the polynomial form is not exact to :data:`_FIT_MAX_ERROR_GREY` (very many
    modes: the fit is ill-conditioned): the renderer then draws from the reference basis. The
    factors are float64 where float32 rounding could reach :data:`_FLOAT32_MAX_ERROR_GREY`.
    """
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
    grey_per_rad = g.grey_2pi / (2 * np.pi)
    if float(np.abs(a @ sol - z).max()) * grey_per_rad > _FIT_MAX_ERROR_GREY:
        return None  # a polynomial in exact arithmetic, but not in float64 at this degree
    tensor = np.zeros((deg + 1, deg + 1, len(modes)))
    for k, (i, m) in enumerate(pairs):
        tensor[i, m] = sol[k]
    # |T_a| <= 1 on the grid's square: the partial sums are at most max|tensor| per radian
    float32_error = float(np.abs(tensor).max()) * grey_per_rad * float(np.finfo(np.float32).eps)
    dtype = np.float32 if float32_error <= _FLOAT32_MAX_ERROR_GREY else np.float64
    cheb_u = np.polynomial.chebyshev.chebvander(u / s, deg).astype(dtype)
    cheb_v = np.polynomial.chebyshev.chebvander(v / s, deg).astype(dtype)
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
