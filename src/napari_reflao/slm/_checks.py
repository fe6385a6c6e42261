"""The checks every SLM path shares: coefficients, their pattern's range, a frame to show."""

from __future__ import annotations

from typing import Any

import numpy as np


def coefficient_vector(c: Any, n_modes: int, name: str = "coefficients") -> np.ndarray:
    """One SLM half's Zernike coefficients as a fresh float ``(n_modes,)`` vector (radians).

    Parameters
    ----------
    c
        Noll ``Z_1 .. Z_K`` coefficients (radians of phase), a 1-D sequence of at least one
        value; ``None`` for a flat half (all zeros).
    n_modes
        ``J``, the length of the result: shorter input is zero-padded, longer input truncated
        to ``Z_1 .. Z_J`` (callers that must not drop modes check the size first).
    name
        What the caller calls ``c`` (e.g. ``"exc_rad"``), for the error message.

    Returns
    -------
    ndarray
        ``(n_modes,)`` float64, a copy; piston ``Z_1`` is 0 (a uniform phase is no degree of
        freedom of the SLM).

    Raises
    ------
    ValueError
        Naming ``name``: not 1-D, empty, or holding NaN or inf.
    """
    out = np.zeros(int(n_modes))
    if c is None:
        return out
    a = np.asarray(c, dtype=float)
    if a.ndim != 1 or a.size < 1:
        raise ValueError(f"{name} must be a 1-D coefficient vector (radians), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    k = min(out.size, a.size)
    out[1:k] = a[1:k]
    return out


MAX_PATTERN_RAD = 1.0e4
"""Largest phase (radians) a pattern may reach, bounded by ``sum_j |c_j| max|Z_j|``: up to it
the frame renderer (float32) draws every pixel within one grey level of the exact float64
pattern (measured: 1e5 rad gives 16 grey levels on a fifth of the pupil, 1e6 rad 128). An
aberration correction reaches tens of radians; more than this is a units mistake."""


def pattern_bound_rad(c: np.ndarray) -> float:
    """Upper bound of ``|sum_j c_j Z_j|`` over the pupil (radians): ``sum_j |c_j| max|Z_j|``.

    ``c``: Noll ``Z_1 .. Z_J`` (radians; piston ignored). ``max|Z_j|`` is ``sqrt(n + 1)`` for
    ``m = 0`` and ``sqrt(2 (n + 1))`` otherwise (RMS-normalised, reached on the rim, which the
    pattern holds beyond the pupil circle).
    """
    from napari_reflao.optics.zernike import noll_to_nm

    a = np.abs(np.asarray(c, dtype=float).ravel())
    peaks = np.array([np.sqrt((2.0 if m else 1.0) * (n + 1))
                      for n, m in (noll_to_nm(j) for j in range(1, a.size + 1))])
    return float(np.dot(a[1:], peaks[1:]))


def check_pattern_range(c: np.ndarray, name: str = "coefficients") -> None:
    """Refuse coefficients whose pattern the renderer cannot draw faithfully.

    Raises
    ------
    ValueError
        When :func:`pattern_bound_rad` exceeds :data:`MAX_PATTERN_RAD`, naming ``name``, the
        bound and the limit.
    """
    bound = pattern_bound_rad(c)
    if bound > MAX_PATTERN_RAD:
        raise ValueError(
            f"{name}: the pattern reaches up to {bound:.3g} rad (sum of |c_j| max|Z_j|), above "
            f"the {MAX_PATTERN_RAD:.0e} rad the SLM frames are drawn faithfully to (within one "
            "grey level); coefficients are radians of phase: check their units and size"
        )


def check_frame(frame: Any, shape: tuple[int, int]) -> np.ndarray:
    """Validate an SLM frame: ``shape`` ``(rows, cols)`` uint8 grey levels.

    Every path to an SLM (the devices, through ``core.setSLMImage`` too, the simulated bench,
    :class:`~napari_reflao.acquisition.Microscope`, the read-back functions) checks frames here,
    so each refuses the same frames with the same words.

    The rule: uint8, or an integer array whose values all lie in 0..255 (converted exactly).
    Everything else is refused, never cast: a float array (a phase map in radians would become
    grey levels 0..6; 300.7 would wrap to 44), bool, complex, or integers outside 0..255
    (Micro-Manager would wrap 1000 to 232).

    Parameters
    ----------
    frame
        The frame (array-like).
    shape
        The SLM's ``(height, width)`` in pixels (``SLMLayout.shape``).

    Returns
    -------
    ndarray
        ``frame`` as an ndarray: not copied when it is uint8, else a uint8 copy.

    Raises
    ------
    ValueError
        Naming the wrong dtype, the values out of range, or the wrong shape.
    """
    f = np.asarray(frame)
    integer = f.dtype.kind in "iu"
    if f.dtype != np.uint8 and not integer:
        raise ValueError(
            f"SLM frame must be uint8 grey levels, got dtype {f.dtype}; convert phases with "
            "napari_reflao.slm.PatternRenderer / frame_from_coefficients"
        )
    if f.shape != tuple(shape):
        raise ValueError(
            f"SLM frame has shape {f.shape}, expected {tuple(shape)} (height, width) for this SLM"
        )
    if f.dtype != np.uint8:
        low, high = (int(v) for v in (f.min(), f.max())) if f.size else (0, 0)
        if low < 0 or high > 255:
            raise ValueError(
                f"SLM frame must be uint8 grey levels 0..255, got {f.dtype} values "
                f"{low}..{high}; the SLM would show them modulo 256 (wrap phases before "
                "converting to grey levels)"
            )
        f = f.astype(np.uint8)
    return f


def check_grey_level(value: Any) -> int:
    """One grey level for a uniform frame (``core.setSLMPixelsTo``): an integer in 0..255.

    Parameters
    ----------
    value
        The level as given.

    Returns
    -------
    int
        The level.

    Raises
    ------
    ValueError
        For a non-integer (``128.5``, ``True``) or a level outside 0..255.
    """
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or not 0 <= int(value) <= 255:
        raise ValueError(f"SLM grey level must be an integer in 0..255, got {value!r}")
    return int(value)
