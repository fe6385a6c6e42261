"""Sample aberrations a microscopist meets: a strength and a spectrum over the Zernike modes.

The paper's recipe (:func:`napari_reflao.datasets.recipe_coefficients`) gives every vector the
same norm and a flat-ish harmonic spectrum shuffled over the modes. A real sample has an unknown
strength and a spectrum that falls with radial order. This module draws coefficient vectors
(Noll ``Z_1 .. Z_J``, RMS-normalised modes, radians, piston 0) of an exact RMS wavefront from
one of four spectra (:data:`SPECTRA`):

``"recipe"``
    The paper's shape: the harmonic sequence ``1 / n`` shuffled over ``Z_2 .. Z_J`` with random
    signs (tip and tilt included, as in the training data), rescaled to the RMS asked for.
``"smooth"``
    Independent Gaussian coefficients whose standard deviation falls with the radial order ``n``
    as ``(n + 1)^(-11/6)`` -- the amplitude scaling of Noll's Kolmogorov-turbulence Zernike
    variances (J. Opt. Soc. Am. 66, 207, 1976), a generic smooth random wavefront. No piston,
    tip or tilt (tip and tilt only move the focus).
``"tissue"``
    Dominated by what refractive-index mismatch and tilted interfaces give in tissue: primary
    and secondary spherical aberration, astigmatism and coma (see :data:`TISSUE_WEIGHTS`), with a
    weak floor on every other mode from defocus up. No piston, tip or tilt.
``"concentrated"``
    Most of the RMS in one or two modes, random which (from defocus up), with random signs:
    :data:`CONCENTRATED_FRACTION` of the variance, split at random between the two; the rest on
    a ``"smooth"`` floor over the other modes. What a depth-induced spherical aberration or a
    tilted coverslip's astigmatism and coma look like. No piston, tip or tilt.

Because the modes are orthonormal, the RMS wavefront of a vector is ``sqrt(sum_{j>=2} c_j^2)``;
every draw is scaled to exactly ``rms_rad``. ``parity="even"`` keeps only the even-m modes
(``Z_j(-rho) = Z_j(rho)``; the pupil-plane mirror case in which excitation and detection add)
and ``parity="odd"`` only the odd ones, before scaling.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from napari_reflao._util import check_float, check_int
from napari_reflao.optics.zernike import noll_to_nm, parity_vector

__all__ = [
    "CONCENTRATED_FRACTION",
    "SPECTRA",
    "TISSUE_WEIGHTS",
    "sample_aberration",
    "spectrum_std",
]

SPECTRA: tuple[str, ...] = ("recipe", "smooth", "tissue", "concentrated")
"""Names of the aberration spectra :func:`sample_aberration` draws from."""

TISSUE_WEIGHTS: dict[int, float] = {
    11: 1.0,  # primary spherical
    22: 0.5,  # secondary spherical
    5: 0.7, 6: 0.7,  # primary astigmatism
    7: 0.7, 8: 0.7,  # primary coma
    12: 0.3, 13: 0.3,  # secondary astigmatism
    16: 0.3, 17: 0.3,  # secondary coma
}
"""Relative standard deviation of the dominant modes of the ``"tissue"`` spectrum (Noll j)."""

CONCENTRATED_FRACTION = 0.85
"""Share of the variance of a ``"concentrated"`` draw in its one or two dominant modes."""

_TISSUE_FLOOR = 0.1  # relative std of every other mode from Z4 (defocus) up
_SMOOTH_EXPONENT = -11.0 / 6.0


def _check_n_modes(n_modes: object) -> int:
    why = "n_modes must be >= 4 (piston, tip, tilt and defocus), got {value}"
    return check_int(n_modes, "n_modes", 4, below=why)


def spectrum_std(spectrum: str, n_modes: int = 28) -> np.ndarray:
    """Relative standard deviation of each mode ``Z_1 .. Z_J`` of a Gaussian spectrum.

    Parameters
    ----------
    spectrum
        ``"smooth"`` or ``"tissue"`` (the recipe is not Gaussian).
    n_modes
        ``J``, the length of the vector (>= 4).

    Returns
    -------
    numpy.ndarray
        ``(J,)`` float, unitless (the draw is scaled to the RMS asked for afterwards); zero for
        piston, tip and tilt.
    """
    n_modes = _check_n_modes(n_modes)
    std = np.zeros(n_modes)
    for j in range(4, n_modes + 1):
        n, _ = noll_to_nm(j)
        if spectrum == "smooth":
            std[j - 1] = (n + 1.0) ** _SMOOTH_EXPONENT
        elif spectrum == "tissue":
            std[j - 1] = TISSUE_WEIGHTS.get(j, _TISSUE_FLOOR)
        else:
            raise ValueError(f"spectrum must be 'smooth' or 'tissue' here, got {spectrum!r}")
    return std


def sample_aberration(
    rng: np.random.Generator | int | None,
    spectrum: str,
    rms_rad: float,
    n_modes: int = 28,
    *,
    parity: str | None = None,
) -> np.ndarray:
    """One sample aberration of an exact RMS wavefront.

    Parameters
    ----------
    rng
        A numpy ``Generator`` or a seed.
    spectrum
        One of :data:`SPECTRA` (see the module docstring).
    rms_rad
        RMS wavefront over the unit pupil, radians (``>= 0``); ``sqrt(sum_{j>=2} c_j^2)`` of the
        result equals it to rounding.
    n_modes
        ``J``: the vector holds ``Z_1 .. Z_J`` (>= 4).
    parity
        ``None`` (all modes), ``"even"`` (even-m modes only) or ``"odd"`` (odd-m modes only).

    Returns
    -------
    numpy.ndarray
        ``(J,)`` float coefficients in radians, piston 0.
    """
    n_modes = _check_n_modes(n_modes)
    if spectrum not in SPECTRA:
        names = ", ".join(map(repr, SPECTRA))
        raise ValueError(f"spectrum must be one of {names}, got {spectrum!r}")
    rms = _check_rms(rms_rad)
    if parity not in (None, "even", "odd"):
        raise ValueError(f"parity must be None, 'even' or 'odd', got {parity!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    keep = np.ones(n_modes, dtype=bool)
    keep[0] = False
    if parity is not None:
        keep &= parity_vector(n_modes) == (1.0 if parity == "even" else -1.0)
    c = np.zeros(n_modes)
    idx = np.flatnonzero(keep)
    if spectrum == "recipe":
        harmonic = 1.0 / np.arange(1, idx.size + 1)
        c[idx] = gen.permutation(harmonic) * gen.choice([-1.0, 1.0], size=idx.size)
    elif spectrum == "concentrated":
        idx = idx[idx >= 3]  # from Z4 (defocus) up
        if idx.size == 0:
            raise ValueError(f"the 'concentrated' spectrum has no {parity} mode in "
                             f"Z4..Z{n_modes}")
        floor = spectrum_std("smooth", n_modes)
        c[idx] = gen.standard_normal(idx.size) * floor[idx]
        count = min(int(gen.integers(1, 3)), idx.size)
        main = gen.choice(idx, size=count, replace=False)
        c[main] = 0.0
        rest = float(np.sum(c**2))
        if rest > 0:
            c *= math.sqrt((1.0 - CONCENTRATED_FRACTION) / rest)
        share = np.array([1.0]) if count == 1 else np.array([u := gen.uniform(0.3, 0.7), 1 - u])
        signs = gen.choice([-1.0, 1.0], size=count)
        c[main] = signs * np.sqrt(CONCENTRATED_FRACTION * share)
    else:
        std = spectrum_std(spectrum, n_modes)
        idx = idx[std[idx] > 0]
        if idx.size == 0:
            raise ValueError(f"the {spectrum!r} spectrum has no {parity} mode in Z1..Z{n_modes}")
        c[idx] = gen.standard_normal(idx.size) * std[idx]
    norm = math.sqrt(float(np.sum(c**2)))
    return c * (rms / norm) if norm > 0 else c


def _check_rms(rms_rad: Any) -> float:
    try:
        return check_float(rms_rad, "rms_rad", ge=0)
    except (TypeError, ValueError):  # also what float() raises: the same message
        raise ValueError(f"rms_rad must be a finite number >= 0, got {rms_rad!r}") from None
