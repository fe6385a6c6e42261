"""Coefficient files: both SLM halves' Zernike coefficients as ``.json`` or ``.npy``.

The one format the SLM and Correction widgets save and load, and a script can read: Noll modes
``Z1..ZJ``, RMS-normalised over the pupil, in radians of phase, excitation then detection.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["COEFFICIENTS_KIND", "load_coefficients", "save_coefficients"]

COEFFICIENTS_KIND = "napari-reflao SLM coefficients"
"""The ``kind`` entry of a ``.json`` coefficients file."""


def save_coefficients(path: str | Path, exc_rad: Any, det_rad: Any, **extra: Any) -> Path:
    """Write both halves' coefficients (radians, Noll ``Z1..ZJ``) to ``path``; return it.

    ``.npy``: one float array ``(2, J)`` (excitation, detection; both of length ``J``).
    ``.json``: ``{"kind", "convention", "exc_rad": [...], "det_rad": [...], **extra}``, where
    ``extra`` are more entries of plain JSON values (e.g. ``content="prediction"``, per-mode
    standard deviations in radians). Any other suffix is a ``ValueError``.
    """
    p = Path(path)
    pair = np.stack([np.asarray(exc_rad, float), np.asarray(det_rad, float)])
    if p.suffix.lower() == ".npy":
        np.save(p, pair)
    elif p.suffix.lower() == ".json":
        p.write_text(json.dumps({
            "kind": COEFFICIENTS_KIND,
            "convention": "Zernike Noll j = 1..J, RMS-normalised, radians of phase",
            "exc_rad": pair[0].tolist(), "det_rad": pair[1].tolist(), **extra,
        }, indent=1) + "\n")
    else:
        raise ValueError(f"{p}: save coefficients as .npy or .json")
    return p


def load_coefficients(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``(exc_rad, det_rad)`` (radians, Noll ``Z1..``) written by :func:`save_coefficients`.

    Also reads a ``.npy`` array ``(J,)`` (the excitation; the detection is then ``[0.0]``, a
    flat half) or ``(2, J)``; a ``.json`` file missing a half gives ``[0.0]`` for it. The two
    may differ in length (:func:`~napari_reflao.slm.coefficient_vector` pads them).

    Raises
    ------
    ValueError
        Another suffix, an unreadable file, a wrong shape, or a value that is not finite.
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            d = json.loads(p.read_text())
            exc = np.asarray(d.get("exc_rad") or [0.0], float)
            det = np.asarray(d.get("det_rad") or [0.0], float)
        except (OSError, ValueError, AttributeError, TypeError) as e:
            raise ValueError(f"{p} is not a coefficients file: {e}") from None
    elif p.suffix.lower() == ".npy":
        a = np.load(p, allow_pickle=False)
        if a.ndim == 1:
            exc, det = a.astype(float), np.zeros(1)
        elif a.ndim == 2 and a.shape[0] == 2:
            exc, det = a[0].astype(float), a[1].astype(float)
        else:
            raise ValueError(f"{p}: expected a (J,) or (2, J) array, got {a.shape}")
    else:
        raise ValueError(f"{p}: load coefficients from .npy or .json")
    for name, v in (("exc_rad", exc), ("det_rad", det)):
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"{p}: {name} must be a finite list of numbers")
    return exc, det
