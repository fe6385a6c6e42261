"""Laser-scanning two-photon images of a bead field: what a two-photon detector records.

A two-photon microscope scans the excitation focus over the sample and records, per scan
position ``s``, the fluorescence excited there (whole-field, non-descanned detection: only the
excitation focus matters). Point-like beads at ``r_k`` emit ``I_exc(r_k - s)^2``, so a frame is

    ``image(s) = sum_k I_exc(r_k - s)^2``,

the bead map correlated with ``I_exc^2`` (:func:`napari_reflao.optics.bead_image` computes the
same by direct evaluation, for any bead positions). Here the frame is one period of the focal
field on the forward model's full-period grid (``2N x 2N`` pixels at pitch ``lambda / 4 NA``,
pixel-centred, the optical axis between the four centre pixels) and the beads sit on the
lattice between pixels, so the correlation is a circular one done by FFT, exactly.

Why the frame's mean is the sensorless metric: the sum of a frame over one period is
``K sum I_exc^2`` for ``K`` beads, whatever the aberration and wherever the beads lie, and
``sum I_exc^2`` over one period at this pitch *is* the two-photon signal of a fluorescent plane
times the diffraction-limited sum (:func:`~napari_reflao.optics.two_photon_signal`). So
``mean(frame) = K T sum(I_0^2) / (2N)^2``: exactly proportional to ``T``. On a real, non-periodic
scan the proportionality holds as long as no bead's (aberrated) image crosses the frame edge:
the beads are therefore kept ``margin_um`` away from it.

The focus is the same at every scan position (isoplanatic), as in
:func:`~napari_reflao.optics.bead_image`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao._util import check_int

if TYPE_CHECKING:
    from napari_reflao.optics.parameters import OpticalParams

__all__ = ["BeadField", "scanned_two_photon_image"]


@dataclass(frozen=True)
class BeadField:
    """A seeded random field of point-like fluorescent beads in the focal plane.

    Attributes
    ----------
    count
        Number of beads ``K`` (>= 1).
    seed
        Seed of their positions (integer >= 0).
    margin_um
        Closest distance of a bead to the frame edge (micrometres): an aberrated bead image
        reaching across the edge would break the proportionality of the frame's mean to the
        two-photon signal (module docstring).
    """

    count: int = 40
    seed: int = 0
    margin_um: float = 8.0

    def __post_init__(self) -> None:
        check_int(self.count, "BeadField.count", 1)
        check_int(self.seed, "BeadField.seed", 0)
        if not (math.isfinite(self.margin_um) and self.margin_um >= 0):
            raise ValueError(f"BeadField.margin_um must be finite and >= 0, got {self.margin_um}")

    def lattice(self, params: OpticalParams) -> np.ndarray:
        """Bead positions as lattice indices ``(row, col)``, shape ``(K, 2)`` int.

        Index ``m`` of the ``2N`` lattice lies at ``(m - N) lambda / 4 NA``: between pixels
        ``m - 1`` and ``m`` of the frame (see :func:`scanned_two_photon_image`).

        Raises
        ------
        ValueError
            When the frame (``N lambda / 2 NA``) is too small for the margin.
        """
        size = 2 * int(params.pupil_size_px)
        pitch_um = 0.25 * params.lambda_over_na_um
        margin = math.ceil(self.margin_um / pitch_um)
        lo, hi = margin, size - margin  # inclusive lo, inclusive hi (index hi sits at the edge)
        if hi < lo:
            raise ValueError(
                f"a {size * pitch_um:.1f} um frame (pupil_size_px={params.pupil_size_px}) "
                f"cannot keep beads {self.margin_um:g} um from its edges"
            )
        rng = np.random.default_rng(np.random.SeedSequence(int(self.seed), spawn_key=(2,)))
        return rng.integers(lo, hi + 1, size=(int(self.count), 2))

    def positions_um(self, params: OpticalParams) -> np.ndarray:
        """Bead positions ``(x, y)`` in micrometres from the optical axis, shape ``(K, 2)``."""
        n = int(params.pupil_size_px)
        pitch_um = 0.25 * params.lambda_over_na_um
        rc = self.lattice(params)
        return np.stack([(rc[:, 1] - n) * pitch_um, (rc[:, 0] - n) * pitch_um], axis=1)

    def map(self, params: OpticalParams) -> np.ndarray:
        """Bead counts per lattice site, ``(2N, 2N)`` float64 (two beads may share a site)."""
        size = 2 * int(params.pupil_size_px)
        out = np.zeros((size, size))
        rc = self.lattice(params)
        np.add.at(out, (rc[:, 0] % size, rc[:, 1] % size), 1.0)
        return out


def scanned_two_photon_image(intensity: np.ndarray, bead_map: np.ndarray) -> np.ndarray:
    """Two-photon scan image of a bead map: ``image(s) = sum_k I(r_k - s)^2``, one focal period.

    Parameters
    ----------
    intensity
        Excitation intensity ``(2N, 2N)`` on the full-period focal grid
        (:attr:`ForwardModel.full_focal_coords`, pitch ``lambda / 4 NA``, axes ``(y, x)``),
        relative to the diffraction-limited peak.
    bead_map
        ``(2N, 2N)`` beads per lattice site (:meth:`BeadField.map`): site ``m`` lies at
        ``(m - N) lambda / 4 NA``.

    Returns
    -------
    ndarray (2N, 2N) float64
        Pixel ``i`` (axes ``(y, x)``) is the scan position ``(i - (2N - 1) / 2) lambda / 4 NA``,
        the grid of ``intensity``. Units of ``I^2`` (relative to the diffraction-limited peak),
        summed over the beads: each bead's image sums to ``sum I^2``. Non-negative.

    Notes
    -----
    With ``x_l = (l - N + 1/2) p`` and ``r_m = (m - N) p``, ``r_m - s_i = x_l`` for
    ``l = m - i + N - 1 (mod 2N)``: the image is the circular convolution of the bead map with
    ``g[q] = I^2[(N - 1 - q) mod 2N]``, exact on the periodic focal field.
    """
    i2 = np.asarray(intensity, dtype=float) ** 2
    b = np.asarray(bead_map, dtype=float)
    if i2.ndim != 2 or i2.shape[0] != i2.shape[1] or i2.shape[0] % 2:
        raise ValueError(f"intensity must be a square (2N, 2N) array, got shape {i2.shape}")
    if b.shape != i2.shape:
        raise ValueError(f"bead_map must have the shape of intensity {i2.shape}, got {b.shape}")
    size = i2.shape[0]
    n = size // 2
    idx = (n - 1 - np.arange(size)) % size
    g = i2[np.ix_(idx, idx)]
    out = np.fft.irfft2(np.fft.rfft2(b) * np.fft.rfft2(g), s=b.shape)
    return np.maximum(out, 0.0)  # FFT round-off (~1e-16 of the peak) below zero
