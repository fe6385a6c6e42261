"""Reading an SLM frame where the light meets it: bilinear samples of one half's reflectance.

The simulated bench renders from the pixels displayed, never from coefficients: each half of
the frame is read at the forward model's grid points mapped through the half's true
registration, settled or part-way through the liquid crystal's transition.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from napari_reflao.slm import SLMLayout


class _HalfSampler:
    """Bilinear sampling of one SLM half at fixed points, precomputed once.

    Equivalent to :func:`napari_reflao.slm.half_field_at` for every frame of the layout: the
    four neighbour indices and weights of each point are constants, and the grey level ->
    complex reflectance map is a 256-entry table (LUT inverse and ``grey_2pi`` folded in).
    """

    def __init__(self, layout: SLMLayout, half: str, x: np.ndarray, y: np.ndarray) -> None:
        g = layout.geometry(half)
        self.shape = np.shape(x)
        px, py = g.pattern_to_pixel(np.ravel(x), np.ravel(y))
        rows, cols = layout.half_shape
        col0 = layout.window(half).start
        x0 = np.floor(px).astype(np.int64)
        y0 = np.floor(py).astype(np.int64)
        fx, fy = px - x0, py - y0
        inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < cols) & (y0 + 1 < rows)
        width = layout.width_px
        base = np.where(inside, y0 * width + x0 + col0, 0)
        self.index = np.stack([base, base + 1, base + width, base + width + 1])
        self.index[:, ~inside] = 0
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        w[:, ~inside] = 0.0
        # single precision, as the bench's forward model (precision="single" by default)
        self.weights = w.astype(np.float32)
        self.outside = (~inside).astype(np.float32)  # beyond the window: a flat (grey 0) SLM
        grey = np.arange(256)
        if layout.lut is not None:
            inverse = np.zeros(256, dtype=np.int64)
            inverse[np.asarray(layout.lut)] = grey
            grey = inverse
        self.phase_of_value = (grey * (2 * np.pi / g.grey_2pi)).astype(np.float32)  # radians
        self.field_of_value = np.exp(1j * self.phase_of_value).astype(np.complex64)

    def _combine(self, v: np.ndarray) -> np.ndarray:
        """Bilinear sum of the four neighbours' reflectances ``v`` (4, P), in place."""
        v *= self.weights
        out: np.ndarray = v[0] + v[1]
        out += v[2]
        out += v[3]
        out += self.outside
        return out.reshape(self.shape)

    def field(self, frame: np.ndarray) -> np.ndarray:
        """Complex reflectance (complex64) at the points for a settled ``frame`` (full SLM)."""
        return self._combine(self.field_of_value[frame.ravel()[self.index]])

    def blended_field(self, old: np.ndarray, new: np.ndarray, w: float) -> np.ndarray:
        """Reflectance while settling: each pixel's phase a fraction ``w`` from old to new."""
        p_old = self.phase_of_value[old.ravel()[self.index]]
        p_new = self.phase_of_value[new.ravel()[self.index]]
        pi = np.float32(np.pi)
        d = np.remainder(p_new - p_old + pi, 2 * pi) - pi  # wrapped difference
        return self._combine(np.exp(1j * (p_old + np.float32(w) * d)))
