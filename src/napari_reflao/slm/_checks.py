"""The two checks every SLM path shares: a coefficient vector, and a frame a device can show."""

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


def check_frame(frame: Any, shape: tuple[int, int]) -> np.ndarray:
    """Validate an SLM frame: ``shape`` ``(rows, cols)`` uint8 grey levels.

    Every path to an SLM (the devices, the simulated bench, :class:`~napari_reflao.acquisition.
    Microscope`, the read-back functions) checks frames here, so each refuses the same frames
    with the same words.

    Parameters
    ----------
    frame
        The frame (array-like).
    shape
        The SLM's ``(height, width)`` in pixels (``SLMLayout.shape``).

    Returns
    -------
    ndarray
        ``frame`` as an ndarray (not copied).

    Raises
    ------
    ValueError
        Naming the wrong dtype or shape. A float phase map is refused, never cast: pymmcore-plus
        would cast it to uint8 silently.
    """
    f = np.asarray(frame)
    if f.dtype != np.uint8:
        raise ValueError(
            f"SLM frame must be uint8 grey levels, got dtype {f.dtype}; convert phases with "
            "napari_reflao.slm.PatternRenderer / frame_from_coefficients"
        )
    if f.shape != tuple(shape):
        raise ValueError(
            f"SLM frame has shape {f.shape}, expected {tuple(shape)} (height, width) for this SLM"
        )
    return f
