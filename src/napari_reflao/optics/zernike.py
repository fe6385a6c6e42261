"""Zernike polynomials in the Noll convention, RMS-normalised over the unit pupil.

Conventions (one everywhere in napari-reflao, see docs/design.md):

- Noll index ``j >= 1``; ``m > 0`` (cosine) for even ``j``, ``m < 0`` (sine) for odd ``j``,
  ``m = 0`` for rotationally symmetric modes.
- ``<Z_j Z_k> = delta_jk`` averaged over the unit disk; zero outside it.
- A coefficient vector ``c`` of length ``J`` holds modes ``Z_1 .. Z_J`` in radians of phase;
  ``c[0]`` is piston and is held at zero by everything that generates coefficients.
- Inversion parity ``Z_j(-rho) = (-1)^m Z_j(rho)``.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial
from typing import cast

import numpy as np

from napari_reflao._util import check_int
from napari_reflao.optics.pupil import Registration, pupil_coordinates

__all__ = [
    "fit_coefficients",
    "nm_to_noll",
    "noll_to_nm",
    "parity",
    "parity_vector",
    "phase_map",
    "pupil_to_slm_matrix",
    "zernike",
    "zernike_basis",
    "zernike_radial",
]


def _check_j(j: int) -> int:
    why = "Noll index j must be >= 1 (Noll indices start at 1), got j={value}"
    return check_int(j, "Noll index j", 1, below=why)


@lru_cache(maxsize=4096)
def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order ``n`` and signed azimuthal frequency ``m`` of Noll mode ``j``.

    Parameters
    ----------
    j
        Noll index, ``j >= 1``.

    Returns
    -------
    (n, m)
        ``m > 0`` for even ``j`` (cosine), ``m < 0`` for odd ``j`` (sine), ``m = 0`` when the
        mode has no azimuthal part.

    Examples
    --------
    >>> [noll_to_nm(j) for j in (1, 2, 3, 4, 5, 6, 11)]
    [(0, 0), (1, 1), (1, -1), (2, 0), (2, -2), (2, 2), (4, 0)]
    """
    j = _check_j(j)
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    first = n * (n + 1) // 2 + 1  # Noll index of the first mode of order n
    k = first
    for am in range(n % 2, n + 1, 2):
        if am == 0:
            if k == j:
                return n, 0
            k += 1
        else:
            for jj in (k, k + 1):
                if jj == j:
                    return n, am if jj % 2 == 0 else -am
            k += 2
    raise AssertionError(f"unreachable: no (n, m) for j={j}")  # pragma: no cover


def nm_to_noll(n: int, m: int) -> int:
    """Noll index of the mode with radial order ``n`` and signed azimuthal frequency ``m``.

    Raises ``ValueError`` when ``(n, m)`` is not a Zernike mode (``|m| > n`` or ``n - |m|`` odd).
    """
    if n < 0 or abs(m) > n or (n - abs(m)) % 2:
        raise ValueError(f"(n, m) = ({n}, {m}) is not a Zernike mode: need |m| <= n, n - |m| even")
    first = n * (n + 1) // 2 + 1
    for j in range(first, first + n + 1):
        if noll_to_nm(j) == (n, m):
            return j
    raise AssertionError("unreachable")  # pragma: no cover


def parity(j: int) -> int:
    """Inversion parity of Noll mode ``j``: ``+1`` if ``Z_j(-rho) = Z_j(rho)`` (even m), else -1."""
    _, m = noll_to_nm(j)
    return 1 if m % 2 == 0 else -1


def parity_vector(n_modes: int) -> np.ndarray:
    """Parities ``(-1)^m`` of modes ``j = 1 .. n_modes``, float array of shape ``(n_modes,)``."""
    if n_modes < 1:
        raise ValueError(f"n_modes must be >= 1, got {n_modes}")
    return np.array([parity(j) for j in range(1, n_modes + 1)], dtype=float)


def zernike_radial(n: int, m: int, rho: np.ndarray) -> np.ndarray:
    """Radial polynomial ``R_n^|m|(rho)`` (unnormalised, ``R(1) = 1``); ``rho`` in pupil radii."""
    am = abs(m)
    rho = np.asarray(rho, dtype=float)
    out = np.zeros_like(rho)
    for s in range((n - am) // 2 + 1):
        c = (
            (-1) ** s
            * factorial(n - s)
            / (factorial(s) * factorial((n + am) // 2 - s) * factorial((n - am) // 2 - s))
        )
        out = out + c * rho ** (n - 2 * s)
    return out


def zernike(j: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """RMS-normalised Zernike mode ``Z_j`` at polar pupil coordinates, without any aperture.

    Parameters
    ----------
    j
        Noll index (>= 1).
    rho
        Radius in units of the pupil radius (dimensionless).
    theta
        Azimuth in radians, ``theta = atan2(y, x)``.

    Returns
    -------
    ndarray
        The polynomial evaluated everywhere (also for ``rho > 1``); apply a pupil mask yourself.
    """
    n, m = noll_to_nm(j)
    r = zernike_radial(n, m, rho)
    if m == 0:
        return cast("np.ndarray", np.sqrt(n + 1.0) * r)
    ang = np.cos(m * theta) if m > 0 else np.sin(-m * theta)
    return cast("np.ndarray", np.sqrt(2.0 * (n + 1.0)) * r * ang)


@lru_cache(maxsize=32)
def _basis_cached(n_modes: int, size: int) -> np.ndarray:
    x, y = pupil_coordinates(size)
    rho = np.hypot(x, y)
    theta = np.arctan2(y, x)
    inside = rho <= 1.0
    out = np.zeros((n_modes, size, size))
    for j in range(1, n_modes + 1):
        out[j - 1] = np.where(inside, zernike(j, rho, theta), 0.0)
    out.setflags(write=False)
    return out


def zernike_basis(n_modes: int, size: int) -> np.ndarray:
    """Modes ``Z_1 .. Z_{n_modes}`` on the pixel-centred ``size x size`` pupil grid.

    Parameters
    ----------
    n_modes
        Number of modes ``J`` (``>= 1``); any number is supported (66 and beyond).
    size
        Pupil grid size ``N`` in pixels; the unit disk spans the grid
        (``x_i = (i - (N - 1) / 2) * 2 / N``, axes ``(y, x)``).

    Returns
    -------
    ndarray, shape (n_modes, size, size), float64, read-only
        Zero outside the unit disk. Cached: do not modify.
    """
    if not isinstance(n_modes, (int, np.integer)) or n_modes < 1:
        raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
    if not isinstance(size, (int, np.integer)) or size < 8:
        raise ValueError(f"size must be an integer >= 8 pixels, got {size!r}")
    return _basis_cached(int(n_modes), int(size))


def _check_coefficients(coefficients: np.ndarray, name: str = "coefficients") -> np.ndarray:
    c = np.asarray(coefficients, dtype=float)
    if c.ndim < 1 or c.shape[-1] < 1:
        raise ValueError(f"{name} must have shape (..., J) with J >= 1, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} contain NaN or inf; every Zernike coefficient must be finite")
    return c


def phase_map(coefficients: np.ndarray, size: int) -> np.ndarray:
    """Phase in radians on the pupil grid from Zernike coefficients.

    Parameters
    ----------
    coefficients
        Shape ``(..., J)``, radians, modes ``Z_1 .. Z_J``.
    size
        Pupil grid size ``N`` (pixels).

    Returns
    -------
    ndarray, shape (..., size, size)
        ``sum_j c_j Z_j``; zero outside the unit disk.
    """
    c = _check_coefficients(coefficients)
    basis = zernike_basis(c.shape[-1], size)
    return np.tensordot(c, basis, axes=([-1], [0]))


def fit_coefficients(
    phase_rad: np.ndarray, n_modes: int, mask: np.ndarray | None = None
) -> np.ndarray:
    """Least-squares Zernike coefficients (radians) of a phase map over the unit disk.

    Parameters
    ----------
    phase_rad
        Phase maps of shape ``(..., N, N)`` on the pixel-centred pupil grid (radians).
    n_modes
        Number of modes ``J`` to fit.
    mask
        Optional boolean ``(N, N)`` region to fit over; default the unit disk.

    Returns
    -------
    ndarray, shape (..., n_modes)
        Coefficients; piston (``c[..., 0]``) is set to zero.
    """
    phase = np.asarray(phase_rad, dtype=float)
    if phase.ndim < 2 or phase.shape[-1] != phase.shape[-2]:
        raise ValueError(f"phase_rad must have shape (..., N, N), got {phase.shape}")
    if not np.all(np.isfinite(phase)):
        raise ValueError("phase_rad contains NaN or inf")
    size = phase.shape[-1]
    basis = zernike_basis(n_modes, size)
    if mask is None:
        x, y = pupil_coordinates(size)
        mask = np.hypot(x, y) <= 1.0
    a = basis[:, mask].T  # (pixels, J)
    b = phase[..., mask]  # (..., pixels)
    sol, *_ = np.linalg.lstsq(a, b.reshape(-1, b.shape[-1]).T, rcond=None)
    out: np.ndarray = sol.T.reshape(*phase.shape[:-2], n_modes)
    out[..., 0] = 0.0
    return out


def pupil_to_slm_matrix(registration: Registration, n_modes: int,
                        size: int = 96, *, modes: tuple[int, ...] | None = None) -> np.ndarray:
    """The ``(J, J)`` matrix taking a pupil phase's coefficients to the SLM pattern that makes it.

    A pattern ``sum_j c_j Z_j`` on an SLM half reaches the objective pupil through
    ``registration`` (:class:`~napari_reflao.optics.pupil.Registration`) as
    ``sum_j c_j Z_j(T(rho))`` (``T`` = its ``to_slm``; beyond
    its pupil circle a pattern holds its rim value, as the forward model draws it). For a
    wanted pupil phase ``sum_i a_i Z_i(rho)`` (Noll ``Z_1 .. Z_J``, radians), ``c = K a`` is
    the least-squares pattern over the unit pupil (``size`` x ``size`` grid): exact for a
    rotation, a fit for a shift or a scale (what ``Z_1 .. Z_J`` of the SLM cannot hold is
    left). Piston rows and columns are zero. Identity registration: ``K = I`` (to the grid's
    orthonormality, ~1e-3).

    With ``modes`` (Noll indices >= 2): the ``(M, M)`` matrix of a pattern that holds only
    those modes, e.g. a system correction over Z5..Z15 -- the least-squares pattern over
    ``modes`` with piston, and tip and tilt where not in ``modes``, left free (the two-photon
    signal of a plane does not see them), wanted phases over ``modes`` too. ``n_modes`` is
    then ignored.
    """
    x, y = pupil_coordinates(int(size))
    inside = np.hypot(x, y) <= 1.0
    xs, ys = registration.to_slm(x[inside], y[inside])
    rho_s, th_s = np.minimum(np.hypot(xs, ys), 1.0), np.arctan2(ys, xs)
    rho, th = np.hypot(x[inside], y[inside]), np.arctan2(y[inside], x[inside])
    if modes is not None:
        m = [int(j) for j in modes]
        if any(j < 2 for j in m) or len(set(m)) != len(m):
            raise ValueError(f"modes must be distinct Noll indices >= 2, got {list(modes)}")
        free = np.stack([np.ones_like(rho)] + [zernike(j, rho, th) for j in (2, 3)
                                               if j not in m], axis=1)
        seen = np.stack([zernike(j, rho_s, th_s) for j in m], axis=1)
        want = np.stack([zernike(j, rho, th) for j in m], axis=1)
        sol = np.linalg.lstsq(np.column_stack([free, seen]), want, rcond=None)[0]
        return np.asarray(sol[free.shape[1]:])
    j_max = int(n_modes)
    seen = np.stack([zernike(j, rho_s, th_s) for j in range(2, j_max + 1)], axis=1)
    want = np.stack([zernike(j, rho, th) for j in range(2, j_max + 1)], axis=1)
    # the constant (piston) is free: fit it alongside and drop it
    design = np.column_stack([np.ones(seen.shape[0]), seen])
    sol = np.linalg.lstsq(design, want, rcond=None)[0][1:]
    k = np.zeros((j_max, j_max))
    k[1:, 1:] = sol
    return k
