"""The one gate before the SLM: a correction about to be displayed, checked against the rig.

Every path that displays a correction -- :meth:`Corrector.apply
<napari_reflao.correction.Corrector.apply>` (and so ``correct``, the closed loop, the hybrid,
the loop and search), the probes of the sensorless searches (:class:`TwoPhotonSignal
<napari_reflao.correction.TwoPhotonSignal>`), the widgets and the CLI -- calls
:func:`check_correction` on what it is about to display, *before* anything reaches the SLM.
A refusal raises :class:`ImplausibleCorrectionError` (a ``ValueError``) whose one-line message
names the bound, the value, the likely cause and what to do; the SLM keeps what it showed.

The bounds (:class:`CorrectionBounds`, radians; docs/correction.md#the-gate-before-the-slm):

- **per mode**, ``|c_j| <= max_mode_rad`` (default 8 rad): the project corrects up to about
  2.5 rad RMS of sample aberration, a strong single-mode aberration is a few radians; 8 rad in
  one mode is three times what any estimate here has reached, and a mapping through a
  near-singular matrix or a broken output layer gives 1e4-1e9 rad;
- **total**, the RMS over ``Z2..ZJ`` of each half ``<= max_rms_rad`` (default 10 rad);
- **the largest phase step between neighbouring SLM pixels** inside the pupil,
  ``max |grad phi| / radius_px <= max_step_rad_per_px`` (default pi/2 rad a pixel): a wrapped
  phase ramp of ``s`` rad a pixel is a blazed grating of ``2 pi / s`` pixels a period, whose
  first-order efficiency is ``sinc^2(s / 2 pi)``: 0.81 at pi/2 (4 px a period), 0.41 at pi (the
  Nyquist limit, where the sign of the ramp is lost). Checked where the SLM's layout is known
  (the half's pupil radius in pixels);
- **finite sigmas** where the uncertainty gate uses them: a NaN sigma (a variance head with a
  zero feature std) would leave every mode "certain".

:func:`check_correspondence_matrix` is the matrix's counterpart, run wherever a correspondence
matrix is loaded or given (:func:`~napari_reflao.correction.load_matrix`, the Corrector).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from napari_reflao._util import noll_ranges

__all__ = [
    "DEFAULT_BOUNDS",
    "CorrectionBounds",
    "IllConditionedMatrixError",
    "ImplausibleCorrectionError",
    "check_correction",
    "check_correspondence_matrix",
    "max_phase_step_rad_per_px",
]

_HALF_NAMES = {"exc": "excitation", "det": "detection"}
_GENERIC_CAUSE = ("a near-singular correspondence matrix, a broken model output layer, or "
                  "coefficients in the wrong units (they are radians of phase)")


class ImplausibleCorrectionError(ValueError):
    """A correction beyond the physical bounds of the rig: refused before the SLM changed."""


class IllConditionedMatrixError(ValueError):
    """A correspondence matrix whose inverse would blow an estimate up (or is all zeros)."""


@dataclass(frozen=True)
class CorrectionBounds:
    """What a correction may be and still be displayed (see the module docstring).

    Attributes
    ----------
    max_mode_rad
        Largest ``|c_j|`` of one mode ``Z2..ZJ`` on either half (radians).
    max_rms_rad
        Largest RMS over ``Z2..ZJ`` of either half's pattern (radians).
    max_step_rad_per_px
        Largest phase step between neighbouring SLM pixels inside the pupil (radians a pixel),
        checked where the SLM layout is known.
    """

    max_mode_rad: float = 8.0
    max_rms_rad: float = 10.0
    max_step_rad_per_px: float = math.pi / 2

    def __post_init__(self) -> None:
        for name in ("max_mode_rad", "max_rms_rad", "max_step_rad_per_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"CorrectionBounds.{name} must be a finite number > 0 "
                                 f"(radians), got {v!r}")
        if self.max_step_rad_per_px > math.pi:
            raise ValueError(
                f"CorrectionBounds.max_step_rad_per_px must be <= pi (a wrapped phase step "
                f"beyond pi a pixel shows the opposite ramp), got {self.max_step_rad_per_px!r}")


DEFAULT_BOUNDS = CorrectionBounds()
"""The gate's bounds unless a Corrector (``bounds=``) or a widget is given others."""

_GRID = 97  # pixel-centred grid over the unit disk for the gradients (odd: the centre on it)


@lru_cache(maxsize=8)
def _gradient_basis(n_modes: int) -> tuple[np.ndarray, np.ndarray]:
    """``d Z_j / dx``, ``d Z_j / dy`` (per unit pupil radius) at the grid points inside the disk."""
    from napari_reflao.optics.zernike import zernike

    h = 2.0 / (_GRID - 1)
    x = np.linspace(-1.0, 1.0, _GRID)
    xx, yy = np.meshgrid(x, x)
    inside = np.hypot(xx, yy) <= 1.0
    gx = np.empty((n_modes, int(inside.sum())))
    gy = np.empty_like(gx)
    for j in range(1, n_modes + 1):  # central differences of the unmasked polynomial
        def z(dx: float, dy: float, j: int = j) -> np.ndarray:
            px, py = xx + dx, yy + dy
            return zernike(j, np.hypot(px, py), np.arctan2(py, px))[inside]

        gx[j - 1] = (z(h / 2, 0.0) - z(-h / 2, 0.0)) / h
        gy[j - 1] = (z(0.0, h / 2) - z(0.0, -h / 2)) / h
    gx.setflags(write=False)
    gy.setflags(write=False)
    return gx, gy


def max_phase_step_rad_per_px(c: Any, radius_px: float) -> float:
    """Largest phase step between neighbouring SLM pixels inside the pupil (radians a pixel).

    Parameters
    ----------
    c
        Noll ``Z1..ZJ`` coefficients of one half (radians; piston ignored).
    radius_px
        The half's pupil radius on the SLM (pixels).

    Returns
    -------
    float
        ``max |grad phi|`` over the unit disk (radians per pupil radius) divided by
        ``radius_px``: the steepest step a pixel of the pattern makes.
    """
    a = np.asarray(c, dtype=float).ravel()
    if a.size < 2:
        return 0.0
    gx, gy = _gradient_basis(a.size)
    g = np.hypot(a[1:] @ gx[1:], a[1:] @ gy[1:])
    return float(g.max()) / float(radius_px)


def _radius_px(layout: Any, half: str) -> float | None:
    if layout is None:
        return None
    try:
        return float(layout.geometry(half).radius_px)
    except (AttributeError, TypeError, ValueError, KeyError):
        return None


def check_correction(
    exc_rad: Any,
    det_rad: Any = None,
    *,
    bounds: CorrectionBounds = DEFAULT_BOUNDS,
    layout: Any = None,
    exc_sigma_rad: Any = None,
    det_sigma_rad: Any = None,
    cause: str | None = None,
) -> None:
    """Refuse a correction the rig should not display; return quietly if it may be displayed.

    Parameters
    ----------
    exc_rad, det_rad
        What each half is about to show: Noll ``Z1..ZJ`` coefficients (radians; ``None``: a
        flat half or one that is not changed).
    bounds
        The gate's bounds (:class:`CorrectionBounds`; default :data:`DEFAULT_BOUNDS`).
    layout
        The SLM's :class:`~napari_reflao.slm.SLMLayout` (each half's pupil radius in pixels),
        for the phase-step bound; ``None``: that bound is not checked.
    exc_sigma_rad, det_sigma_rad
        The per-mode sigmas (radians) the uncertainty gate is about to use, or ``None``.
    cause
        The likely cause of an implausible value, as the caller knows it (e.g. "the
        correspondence matrix maps ..."); default: a near-singular matrix, a broken model
        output layer, or coefficients in the wrong units.

    Raises
    ------
    ImplausibleCorrectionError
        One line: which half, the bound, the value, the likely cause, what to do; the caller
        has displayed nothing.
    """
    why = cause or _GENERIC_CAUSE
    change = ("to change a bound: Corrector(bounds=CorrectionBounds(...)), "
              "docs/correction.md#the-gate-before-the-slm")
    for half, value, sigma in (("exc", exc_rad, exc_sigma_rad), ("det", det_rad, det_sigma_rad)):
        name = _HALF_NAMES[half]
        if sigma is not None:
            s = np.asarray(sigma, dtype=float).ravel()
            bad = [j + 1 for j in np.flatnonzero(~np.isfinite(s)) if j > 0]
            if bad:
                raise ImplausibleCorrectionError(
                    f"refused before the SLM: the {name} sigmas of {noll_ranges(bad)} are "
                    f"{s[bad[0] - 1]} (not finite), so the uncertainty gate cannot judge the "
                    "modes; likely a broken variance head (e.g. a zero feature std in its "
                    "normalisation): retrain it (reflao train-uncertainty) or turn the gate off "
                    "(uncertainty_threshold=None, --no-uncertainty-gate); nothing was displayed")
        if value is None:
            continue
        c = np.asarray(value, dtype=float).ravel()
        if c.size < 2:
            continue
        if not np.all(np.isfinite(c)):
            bad = [j + 1 for j in np.flatnonzero(~np.isfinite(c))]
            raise ImplausibleCorrectionError(
                f"refused before the SLM: the {name} correction holds {c[bad[0] - 1]} in "
                f"{noll_ranges(bad)}; likely {why}; nothing was displayed")
        modes = np.abs(c[1:])
        j = int(np.argmax(modes)) + 2
        if modes[j - 2] > bounds.max_mode_rad:
            raise ImplausibleCorrectionError(
                f"refused before the SLM: the {name} correction's Z{j} is {c[j - 1]:.3g} rad, "
                f"beyond the gate's {bounds.max_mode_rad:g} rad a mode (max_mode_rad); likely "
                f"{why}; nothing was displayed ({change})")
        rms = float(np.sqrt(np.sum(c[1:] ** 2)))
        if rms > bounds.max_rms_rad:
            raise ImplausibleCorrectionError(
                f"refused before the SLM: the {name} correction is {rms:.3g} rad RMS "
                f"(Z2-Z{c.size}), beyond the gate's {bounds.max_rms_rad:g} rad RMS a half "
                f"(max_rms_rad); likely {why}; nothing was displayed ({change})")
        radius = _radius_px(layout, half)
        if radius is not None:
            step = max_phase_step_rad_per_px(c, radius)
            if step > bounds.max_step_rad_per_px:
                raise ImplausibleCorrectionError(
                    f"refused before the SLM: the {name} pattern steps by {step:.3g} rad "
                    f"between neighbouring SLM pixels (pupil radius {radius:g} px), beyond the "
                    f"{bounds.max_step_rad_per_px:.3g} rad a pixel the SLM shows faithfully "
                    f"(max_step_rad_per_px; a wrapped ramp of 4 px a period diffracts 81 %); "
                    f"likely {why}, or a pupil radius too small for this pattern; nothing was "
                    f"displayed ({change})")


def check_correspondence_matrix(
    matrix: Any, *, min_singular: float = 0.1, max_condition: float = 100.0, where: str = ""
) -> np.ndarray:
    """Refuse a correspondence matrix whose inverse would blow an estimate up; return it.

    The guide-star mapping solves ``d = M e`` for ``e`` over ``Z2..ZJ`` (piston is not
    observable). A mirror's matrix is ``diag((-1)^m)``: singular values 1, condition number 1.
    A matrix whose smallest singular value is below ``min_singular`` multiplies an estimate by
    more than ``1 / min_singular`` (``1e-9 * I``: by 1e9); one whose condition number exceeds
    ``max_condition`` amplifies the error of some modes that much more than others; an
    all-zero matrix maps nothing at all.

    Parameters
    ----------
    matrix
        ``(J, J)`` (radians of detection per radian of excitation).
    min_singular
        Smallest singular value of ``M[1:, 1:]`` accepted (default 0.1).
    max_condition
        Largest condition number of ``M[1:, 1:]`` accepted (default 100).
    where
        What the matrix is (a file name), for the message.

    Returns
    -------
    ndarray
        ``matrix`` as a float array.

    Raises
    ------
    IllConditionedMatrixError
        Naming the condition number, the smallest singular value and what to do.
    """
    m = np.asarray(matrix, dtype=float)
    what = f"{where}: the correspondence matrix" if where else "the correspondence matrix"
    todo = ("measure it again (reflao calibrate matrix, a mirror at focus, enough "
            "modulations), or use the point mapping")
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 2:
        raise IllConditionedMatrixError(f"{what} must be square J x J (J >= 2), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise IllConditionedMatrixError(f"{what} holds NaN or inf: {todo}")
    s = np.linalg.svd(m[1:, 1:], compute_uv=False)
    if s[0] == 0:
        raise IllConditionedMatrixError(
            f"{what} is all zeros over Z2-Z{m.shape[0]}: it maps no excitation mode to any "
            f"detection mode; {todo}")
    condition = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if s[-1] < min_singular or condition > max_condition:
        raise IllConditionedMatrixError(
            f"{what} is near-singular: smallest singular value {s[-1]:.3g} (at least "
            f"{min_singular:g}: a mirror's is 1), condition number {condition:.3g} (at most "
            f"{max_condition:g}); its inverse would multiply an estimate by up to "
            f"{1 / s[-1] if s[-1] > 0 else math.inf:.3g}: {todo}")
    return m
