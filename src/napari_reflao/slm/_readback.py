"""SLM frames -> what they show: the wrapped phase, the complex field, fitted Zernike coefficients.

The inverse of :mod:`napari_reflao.slm._render`: the simulated bench reads the displayed frame
with :func:`half_field_at`, a script or widget reads a frame back into coefficients with
:func:`coefficients_from_frame`. The layout's look-up table is undone first.
"""

from __future__ import annotations

import numpy as np

from napari_reflao.optics.zernike import zernike
from napari_reflao.slm._checks import check_frame
from napari_reflao.slm._layout import HALVES, SLMLayout


def _grey_of(frame: np.ndarray, layout: SLMLayout) -> np.ndarray:
    if layout.lut is None:
        return frame
    inverse = np.zeros(256, dtype=np.uint8)
    inverse[np.asarray(layout.lut)] = np.arange(256, dtype=np.uint8)
    grey: np.ndarray = inverse[frame]
    return grey


def phase_from_frame(frame: np.ndarray, half: str, layout: SLMLayout | None = None) -> np.ndarray:
    """Wrapped phase (radians in ``[0, 2 pi)``) displayed on one half of an SLM frame.

    Parameters
    ----------
    frame
        The uint8 frame ``(height, width)`` (checked by :func:`check_frame`).
    half
        ``"exc"`` or ``"det"``.
    layout
        SLM size, geometry and LUT (default :class:`SLMLayout`).

    Returns
    -------
    ndarray
        ``(height, width // 2)`` float, radians.
    """
    layout = layout if layout is not None else SLMLayout()
    f = _grey_of(check_frame(frame, layout.shape), layout)
    g = layout.geometry(half)
    return f[:, layout.window(half)].astype(float) * (2 * np.pi / g.grey_2pi)


def half_field_at(
    frame: np.ndarray, half: str, x: np.ndarray, y: np.ndarray, layout: SLMLayout | None = None
) -> np.ndarray:
    """Complex reflectance ``exp(i phi)`` of one half at pattern coordinates ``(x, y)``.

    Parameters
    ----------
    frame, half
        As :func:`phase_from_frame`.
    x, y
        Points in pupil radii of the half's pattern (any matching shapes).
    layout
        As :func:`phase_from_frame`.

    Notes
    -----
    Bilinear interpolation of the complex field (not of the wrapped phase, which would smear the
    2 pi steps); points outside the half window see a flat (grey 0) SLM.
    """
    layout = layout if layout is not None else SLMLayout()
    f = _grey_of(check_frame(frame, layout.shape), layout)[:, layout.window(half)]
    g = layout.geometry(half)
    px, py = g.pattern_to_pixel(x, y)
    rows, cols = f.shape
    x0 = np.floor(px).astype(int)
    y0 = np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    out = np.ones(np.shape(px), dtype=complex)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < cols) & (y0 + 1 < rows)
    xi, yi, ax, ay = x0[inside], y0[inside], fx[inside], fy[inside]
    k = 2j * np.pi / g.grey_2pi

    def at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        field: np.ndarray = np.exp(k * f[r, c])
        return field

    out[inside] = (
        at(yi, xi) * (1 - ax) * (1 - ay)
        + at(yi, xi + 1) * ax * (1 - ay)
        + at(yi + 1, xi) * (1 - ax) * ay
        + at(yi + 1, xi + 1) * ax * ay
    )
    return out


def coefficients_from_frame(
    frame: np.ndarray, n_modes: int = 28, layout: SLMLayout | None = None
) -> np.ndarray:
    """Zernike coefficients ``(2, n_modes)`` (exc, det; radians, piston 0) shown in an SLM frame.

    Parameters
    ----------
    frame
        As :func:`phase_from_frame`.
    n_modes
        ``J``: Noll modes ``Z_1 .. Z_J`` fitted per half (>= 2).
    layout
        As :func:`phase_from_frame`.

    Notes
    -----
    First fits the *wrapped-phase gradients* inside each pupil circle (wrapped neighbour
    differences equal the true ones while the pattern changes by less than pi per SLM pixel, so
    no phase unwrapping is needed), then refines on the wrapped residual phase. The round trip
    recovers coefficients to within grey-level quantisation.
    """
    layout = layout if layout is not None else SLMLayout()
    if n_modes < 2:
        raise ValueError(f"n_modes must be >= 2, got {n_modes}")
    out = np.zeros((2, n_modes))
    for k, half in enumerate(HALVES):
        g = layout.geometry(half)
        phase = phase_from_frame(frame, half, layout)
        # fit on a sub-grid of pixels (every `step` pixels) for speed; differences stay 1 px
        step = max(1, int(g.radius_px // 60))
        rows, cols = phase.shape
        yy, xx = np.mgrid[0 : rows - 1 : step, 0 : cols - 1 : step].astype(float)
        x, y = g.pixel_to_pattern(xx, yy)
        xr, yr = g.pixel_to_pattern(xx + 1, yy)
        xd, yd = g.pixel_to_pattern(xx, yy + 1)
        inside = (np.hypot(x, y) < 1) & (np.hypot(xr, yr) < 1) & (np.hypot(xd, yd) < 1)
        if inside.sum() < 4 * n_modes:
            raise ValueError(f"the {half} pupil circle lies (mostly) outside its SLM half")
        iy, ix = yy[inside].astype(int), xx[inside].astype(int)
        dphx = np.angle(np.exp(1j * (phase[iy, ix + 1] - phase[iy, ix])))
        dphy = np.angle(np.exp(1j * (phase[iy + 1, ix] - phase[iy, ix])))

        def z(a: np.ndarray, b: np.ndarray, j: int) -> np.ndarray:
            return zernike(j, np.hypot(a, b), np.arctan2(b, a))

        cols_ = []
        for j in range(2, n_modes + 1):
            z0 = z(x[inside], y[inside], j)
            dzx = z(xr[inside], yr[inside], j) - z0
            dzy = z(xd[inside], yd[inside], j) - z0
            cols_.append(np.concatenate([dzx, dzy]))
        coarse, *_ = np.linalg.lstsq(
            np.stack(cols_, axis=1), np.concatenate([dphx, dphy]), rcond=None
        )
        # refine on the phase itself: the residual against the coarse fit is small, so wrapping
        # it is harmless, and fitting values (not 1-px steps) averages the grey-level staircase
        zs = np.stack([z(x[inside], y[inside], j) for j in range(2, n_modes + 1)], axis=1)
        resid = np.angle(np.exp(1j * (phase[iy, ix] - zs @ coarse)))
        fine, *_ = np.linalg.lstsq(np.column_stack([np.ones(len(resid)), zs]), resid, rcond=None)
        out[k, 1:] = coarse + fine[1:]
    return out
