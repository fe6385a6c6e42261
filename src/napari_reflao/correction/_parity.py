"""How far a measured correspondence matrix is from an ideal inverting reflector's."""

from __future__ import annotations

from typing import Any

import numpy as np

from napari_reflao.optics.zernike import parity_vector

__all__ = ["deviation_from_parity"]


def deviation_from_parity(matrix: Any) -> float:
    """Relative distance of a correspondence matrix ``(J, J)`` from ``diag((-1)^m)``.

    With an inverting reflector (a mirror at the sample plane) the physics predicts
    ``M = diag((-1)^m)`` for the matrix of
    :func:`~napari_reflao.correction.measure_correspondence` (``d = M e``, radians of
    detection per radian of excitation; :func:`~napari_reflao.optics.parity_vector`). The
    deviation is ``|M - diag((-1)^m)| / |diag((-1)^m)|`` over modes ``Z2..ZJ`` (Frobenius norms,
    piston left out): dimensionless, 0 for the ideal reflector, 1 for a zero matrix.
    """
    m = np.asarray(matrix, float)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 2:
        raise ValueError(f"a correspondence matrix is (J, J) with J >= 2, got {m.shape}")
    m = m[1:, 1:]
    ideal = np.diag(parity_vector(m.shape[0] + 1)[1:])
    return float(np.linalg.norm(m - ideal) / np.linalg.norm(ideal))
