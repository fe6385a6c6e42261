"""Zernike coefficients -> SLM frames: the reference pattern, a cached-basis renderer, grey levels.

On each half a pupil circle of ``radius_px`` around ``centre_px`` carries the Zernike pattern;
pattern coordinates are in units of that radius. As in the forward model
(``docs/design-notes.md``), the pattern holds its rim value beyond the circle (``rho`` clamped
to 1), so the displayed phase is continuous.

Grey levels: the phase is wrapped to ``[0, 2 pi)`` and ``g = round(grey_2pi * phi / 2 pi) mod 256``
(``grey_2pi`` = 256 by default: the grey level that gives 2 pi); an optional look-up table maps
``g`` to the value actually sent to the device.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from napari_reflao.optics.zernike import zernike
from napari_reflao.slm._checks import check_pattern_range, coefficient_vector
from napari_reflao.slm._layout import SLMGeometry, SLMLayout


def _pattern_grid(geometry: SLMGeometry, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    x, y = geometry.pixel_to_pattern(xx, yy)
    return np.minimum(np.hypot(x, y), 1.0), np.arctan2(y, x)


def pattern_phase(
    coefficients: np.ndarray, geometry: SLMGeometry, shape: tuple[int, int]
) -> np.ndarray:
    """Unwrapped phase (radians) of a Zernike pattern over a half window of ``shape`` (rows, cols).

    ``sum_j c_j Z_j(min(rho, 1), theta)`` in the half's pattern coordinates.

    Parameters
    ----------
    coefficients
        Noll ``Z_1 .. Z_J`` (radians; piston ignored), see :func:`coefficient_vector`.
    geometry
        Where the pupil lies on the half.
    shape
        ``(rows, cols)`` of the half window (pixels).
    """
    c = coefficient_vector(coefficients, np.size(coefficients), "coefficients")
    rho, theta = _pattern_grid(geometry, shape)
    phi = np.zeros(shape)
    for j, cj in enumerate(c, start=1):
        if cj != 0.0:  # piston is 0
            phi += cj * zernike(j, rho, theta)
    return phi


class PatternRenderer:
    """Fast SLM frames: the Zernike basis of each half is computed once (float32) and cached.

    ``n_modes`` modes per half cost ``2 * n_modes * rows * cols * 4`` bytes (250 MB for 28 modes
    on a 1920 x 1152 SLM); a frame is then two matrix-vector products (~20 ms).
    """

    def __init__(self, layout: SLMLayout | None = None, n_modes: int = 28) -> None:
        self.layout = layout if layout is not None else SLMLayout()
        if n_modes < 2:
            raise ValueError(f"n_modes must be >= 2, got {n_modes}")
        self.n_modes = n_modes
        self._basis: dict[str, np.ndarray] = {}

    def _half_basis(self, half: str) -> np.ndarray:
        if half not in self._basis:
            g = self.layout.geometry(half)
            rho, theta = _pattern_grid(g, self.layout.half_shape)
            b = np.empty((self.n_modes - 1, rho.size), dtype=np.float32)
            for j in range(2, self.n_modes + 1):
                b[j - 2] = zernike(j, rho, theta).ravel()
            self._basis[half] = b
        return self._basis[half]

    def _modes(self, half: str, c: Any) -> np.ndarray:
        """Checked coefficients of one half -> ``Z_2 .. Z_J`` (radians, zero-padded to J)."""
        # checked at full length first: a mode beyond the basis is refused, not truncated
        a = coefficient_vector(c, max(self.n_modes, np.size(c)), f"{half}_rad")
        if a.size > self.n_modes:
            raise ValueError(
                f"{half}_rad has {a.size} modes; this renderer was built for {self.n_modes}"
            )
        check_pattern_range(a, f"{half}_rad")  # beyond it the float32 frame is wrong, silently
        return a[1:]

    def frame(self, exc_rad: np.ndarray | None, det_rad: np.ndarray | None) -> np.ndarray:
        """The uint8 frame for (exc, det) coefficients (radians; ``None`` = flat half)."""
        lay = self.layout
        frame = np.zeros(lay.shape, dtype=np.uint8)
        for half, c in (("exc", exc_rad), ("det", det_rad)):
            if c is None:
                continue
            coef = self._modes(half, c).astype(np.float32)
            phi = (coef @ self._half_basis(half)).reshape(lay.half_shape)
            frame[:, lay.window(half)] = _to_grey(phi, lay.geometry(half))
        if lay.lut is not None:
            frame = np.asarray(lay.lut, dtype=np.uint8)[frame]
        return frame


def _to_grey(phase_rad: np.ndarray, geometry: SLMGeometry) -> np.ndarray:
    # round(G * mod(phi, 2 pi) / 2 pi) mod G == round(G * phi / 2 pi) mod G: rounding commutes
    # with the integer shift, so wrap on integers (fast) instead of on floats
    levels = np.rint(phase_rad * np.float32(geometry.grey_2pi / (2 * np.pi))).astype(np.int32)
    if geometry.grey_2pi == 256:
        return (levels & 255).astype(np.uint8)
    return np.remainder(levels, geometry.grey_2pi).astype(np.uint8)


def frame_from_coefficients(
    exc_rad: np.ndarray | None, det_rad: np.ndarray | None, layout: SLMLayout | None = None
) -> np.ndarray:
    """The full SLM frame (uint8, ``(height, width)``) for excitation and detection coefficients.

    Parameters
    ----------
    exc_rad, det_rad
        Zernike coefficients (radians, Noll ``Z_1 .. Z_J``) for the left and right halves;
        ``None`` for a flat half.
    layout
        SLM size and per-half geometry (default :class:`SLMLayout`).
    """
    layout = layout if layout is not None else SLMLayout()
    frame = np.zeros(layout.shape, dtype=np.uint8)
    for half, c in (("exc", exc_rad), ("det", det_rad)):
        if c is None:
            continue
        g = layout.geometry(half)
        frame[:, layout.window(half)] = _to_grey(pattern_phase(c, g, layout.half_shape), g)
    if layout.lut is not None:
        frame = np.asarray(layout.lut, dtype=np.uint8)[frame]
    return frame
