"""Zernike coefficients <-> SLM frames: two halves, pupil geometry, phase wrapping, grey levels.

The SLM (Meadowlark HSP1920: 1920 x 1152 pixels, 8-bit) is split into a left half for the
excitation path and a right half for the detection path. On each half a pupil circle of
``radius_px`` around ``centre_px`` carries the Zernike pattern; pattern coordinates are in units
of that radius. As in the forward model (``docs/design-notes.md``), the pattern holds its rim
value beyond the circle (``rho`` clamped to 1), so the displayed phase is continuous.

Grey levels: the phase is wrapped to ``[0, 2 pi)`` and ``g = round(grey_2pi * phi / 2 pi) mod 256``
(``grey_2pi`` = 256 by default: the grey level that gives 2 pi); an optional look-up table maps
``g`` to the value actually sent to the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from napari_reflao.optics.zernike import zernike

__all__ = [
    "PatternRenderer",
    "SLMGeometry",
    "SLMLayout",
    "coefficients_from_frame",
    "frame_from_coefficients",
    "half_field_at",
    "pattern_phase",
    "phase_from_frame",
]

HALVES = ("exc", "det")


@dataclass(frozen=True)
class SLMGeometry:
    """Where the pupil lies on one SLM half and how phase is written there.

    Attributes
    ----------
    centre_x_px, centre_y_px
        Pupil centre in pixels of the half's own window (x along columns, y along rows).
    radius_px
        Pupil radius on the SLM (pixels).
    rotation_deg
        Rotation of the pattern (degrees, counter-clockwise in the pupil frame).
    flip_x
        Mirror the pattern along x (a relay that mirrors the beam).
    grey_2pi
        Grey level that produces a 2 pi phase shift (1..256; 256 for a linearised device).
    """

    centre_x_px: float = 480.0
    centre_y_px: float = 576.0
    radius_px: float = 450.0
    rotation_deg: float = 0.0
    flip_x: bool = False
    grey_2pi: int = 256

    def __post_init__(self) -> None:
        for name in ("centre_x_px", "centre_y_px", "radius_px", "rotation_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"SLMGeometry.{name} must be a finite number, got {v!r}")
        if self.radius_px < 8:
            raise ValueError(f"SLMGeometry.radius_px must be >= 8 pixels, got {self.radius_px}")
        if not (isinstance(self.grey_2pi, (int, np.integer)) and 1 <= self.grey_2pi <= 256):
            raise ValueError(
                f"SLMGeometry.grey_2pi must be an integer in 1..256, got {self.grey_2pi!r}"
            )

    def pixel_to_pattern(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half-window pixel coordinates -> pattern coordinates (pupil radii)."""
        xs = (np.asarray(x_px, dtype=float) - self.centre_x_px) / self.radius_px
        # y grows with the row index, as on the pupil grid (``pupil_coordinates``)
        ys = (np.asarray(y_px, dtype=float) - self.centre_y_px) / self.radius_px
        if self.flip_x:
            xs = -xs
        a = math.radians(self.rotation_deg)
        return math.cos(a) * xs + math.sin(a) * ys, -math.sin(a) * xs + math.cos(a) * ys

    def pattern_to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pattern coordinates (pupil radii) -> half-window pixel coordinates (inverse map)."""
        a = math.radians(self.rotation_deg)
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        xs = math.cos(a) * x - math.sin(a) * y
        ys = math.sin(a) * x + math.cos(a) * y
        if self.flip_x:
            xs = -xs
        return self.centre_x_px + xs * self.radius_px, self.centre_y_px + ys * self.radius_px


@dataclass(frozen=True)
class SLMLayout:
    """The whole SLM: size and the geometry of both halves (left: excitation, right: detection).

    Attributes
    ----------
    width_px, height_px
        Full frame size (pixels); each half is ``width_px // 2`` wide.
    exc, det
        Geometry of each half, in that half's window coordinates.
    lut
        Optional look-up table (256 uint8 values) applied to grey levels before display.
    """

    width_px: int = 1920
    height_px: int = 1152
    exc: SLMGeometry = field(default_factory=SLMGeometry)
    det: SLMGeometry = field(default_factory=SLMGeometry)
    lut: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 32:
                raise ValueError(f"SLMLayout.{name} must be an integer >= 32, got {v!r}")
        if self.width_px % 2:
            raise ValueError(f"SLMLayout.width_px must be even (two halves), got {self.width_px}")
        if self.lut is not None:
            lut = tuple(int(v) for v in self.lut)
            if len(lut) != 256 or min(lut) < 0 or max(lut) > 255:
                raise ValueError("SLMLayout.lut must hold 256 values in 0..255")
            object.__setattr__(self, "lut", lut)

    @property
    def half_shape(self) -> tuple[int, int]:
        """(rows, columns) of one half."""
        return self.height_px, self.width_px // 2

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the whole frame."""
        return self.height_px, self.width_px

    def geometry(self, half: str) -> SLMGeometry:
        """Geometry of ``"exc"`` or ``"det"``."""
        if half not in HALVES:
            raise ValueError(f"half must be 'exc' or 'det', got {half!r}")
        return self.exc if half == "exc" else self.det

    def with_geometry(self, half: str, **changes: object) -> SLMLayout:
        """A copy with one half's geometry changed."""
        g = replace(self.geometry(half), **changes)  # type: ignore[arg-type]
        return replace(self, exc=g) if half == "exc" else replace(self, det=g)

    def window(self, half: str) -> slice:
        """Column slice of a half in the full frame."""
        w = self.width_px // 2
        return slice(0, w) if half == "exc" else slice(w, 2 * w)


def _coefficients(c: object, name: str) -> np.ndarray:
    a = np.asarray(c, dtype=float)
    if a.ndim != 1 or a.size < 1:
        raise ValueError(f"{name} must be a 1-D coefficient vector (radians), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _pattern_grid(geometry: SLMGeometry, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    x, y = geometry.pixel_to_pattern(xx, yy)
    return np.minimum(np.hypot(x, y), 1.0), np.arctan2(y, x)


def pattern_phase(
    coefficients: np.ndarray, geometry: SLMGeometry, shape: tuple[int, int]
) -> np.ndarray:
    """Unwrapped phase (radians) of a Zernike pattern over a half window of ``shape`` (rows, cols).

    ``sum_j c_j Z_j(min(rho, 1), theta)`` in the half's pattern coordinates; piston ignored.
    """
    c = _coefficients(coefficients, "coefficients")
    rho, theta = _pattern_grid(geometry, shape)
    phi = np.zeros(shape)
    for j, cj in enumerate(c, start=1):
        if j > 1 and cj != 0.0:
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

    def _modes(self, half: str, c: object) -> np.ndarray:
        """Checked coefficients of one half -> ``Z_2 .. Z_J`` (radians, zero-padded to J)."""
        a = _coefficients(c, f"{half}_rad")
        if a.size > self.n_modes:
            raise ValueError(
                f"{half}_rad has {a.size} modes; this renderer was built for {self.n_modes}"
            )
        coef = np.zeros(self.n_modes - 1)
        coef[: a.size - 1] = a[1:]
        return coef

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


def _check_frame(frame: np.ndarray, layout: SLMLayout) -> np.ndarray:
    f = np.asarray(frame)
    if f.shape != layout.shape:
        raise ValueError(
            f"SLM frame has shape {f.shape}, expected {layout.shape} (height, width) for this SLM"
        )
    if f.dtype != np.uint8:
        raise ValueError(f"SLM frame must be uint8 grey levels, got dtype {f.dtype}")
    return f


def _grey_of(frame: np.ndarray, layout: SLMLayout) -> np.ndarray:
    if layout.lut is None:
        return frame
    inverse = np.zeros(256, dtype=np.uint8)
    inverse[np.asarray(layout.lut)] = np.arange(256, dtype=np.uint8)
    return inverse[frame]


def phase_from_frame(frame: np.ndarray, half: str, layout: SLMLayout | None = None) -> np.ndarray:
    """Wrapped phase (radians in ``[0, 2 pi)``) displayed on one half of an SLM frame."""
    layout = layout if layout is not None else SLMLayout()
    f = _grey_of(_check_frame(frame, layout), layout)
    g = layout.geometry(half)
    return f[:, layout.window(half)].astype(float) * (2 * np.pi / g.grey_2pi)


def half_field_at(
    frame: np.ndarray, half: str, x: np.ndarray, y: np.ndarray, layout: SLMLayout | None = None
) -> np.ndarray:
    """Complex reflectance ``exp(i phi)`` of one half at pattern coordinates ``(x, y)``.

    ``x, y`` are in pupil radii of the half's pattern.

    Bilinear interpolation of the complex field (not of the wrapped phase, which would smear the
    2 pi steps); points outside the half window see a flat (grey 0) SLM.
    """
    layout = layout if layout is not None else SLMLayout()
    f = _grey_of(_check_frame(frame, layout), layout)[:, layout.window(half)]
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
        return np.exp(k * f[r, c])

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
    """Zernike coefficients ``(2, n_modes)`` (exc, det; radians) displayed in an SLM frame.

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
