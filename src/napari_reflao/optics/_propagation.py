"""Propagation off the pupil plane: a thin layer above the reflector, an off-conjugate SLM.

Paraxial Fresnel propagation, each step a chirp between two matrix DFTs: focus <-> a layer at
``layer_distance_um`` from the reflector (there and back), and the excitation SLM field over
``exc_slm_offset_mm`` (in SLM space) onto the objective pupil.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao.optics._grids import Array, _apply, _dft, _Grids
from napari_reflao.optics.pupil import pupil_polar
from napari_reflao.optics.zernike import zernike

if TYPE_CHECKING:
    from napari_reflao.optics.parameters import Sample


class _Propagation(_Grids):
    """The Fresnel propagators of a model: a part of :class:`~napari_reflao.optics.ForwardModel`."""

    def _chirp_coefficient(self, distance_um: float) -> float:
        """Quadratic phase (rad per (lambda/NA)^2) of propagating a focus by ``distance_um``."""
        p = self.params
        return math.pi * p.n_immersion * p.wavelength_um / (p.na**2 * distance_um)

    def _check_chirp(self, alpha: float, what: str) -> None:
        # local spatial frequency of the chirp at the edge of the focal period, in pupil radii
        spread = alpha * (self.params.focal_period / 2) / math.pi
        if spread > 0.9:
            raise ValueError(
                f"{what} is too short for pupil_size_px={self._n}: the Fresnel chirp spreads the "
                f"pupil by {spread:.2f} pupil radii (limit 0.9); increase the distance or "
                "reduce pupil_size_px"
            )

    def _layer_ops(self, distance_um: float) -> tuple[Array, Array, Array]:
        """Matrices of the paraxial focus <-> layer propagation (see module notes)."""

        def make() -> tuple[Array, Array, Array]:
            alpha = self._chirp_coefficient(distance_um)
            self._check_chirp(alpha, f"layer_distance_um={distance_um}")
            c = np.exp(1j * alpha * self._u2**2)
            g = _dft(self._u2, self._r, -1, self._drho)  # pupil N -> focal 2N
            h = _dft(self._r2, self._u2, +1, 0.25)  # focal -> ext pupil (inverse)
            k = _dft(self._u2, self._r2, -1, self._drho)  # ext pupil -> focal
            coll_ext = _dft(self._r2, self._u2, -1, 0.25)  # focal -> ext pupil (collection)
            coll_ext_inv = _dft(self._u2, self._r2, +1, self._drho)
            coll_n = _dft(self._r, self._u2, -1, 0.25)
            to_layer = h @ (np.conj(c)[:, None] * g)  # (2N, N)
            bounce = coll_ext @ ((c**2)[:, None] * k)  # (2N, 2N): layer -> mirror -> layer
            from_layer = coll_n @ (np.conj(c)[:, None] * coll_ext_inv)  # (N, 2N)
            xp = self.xp
            return xp.complex(to_layer), xp.complex(bounce), xp.complex(from_layer)

        return self._const(("layer", distance_um), make)

    def _layer_phase_ext(self, coeffs: np.ndarray) -> Array:
        """Layer phase on the extended pupil grid; beyond the pupil edge held at its rim value."""

        def make() -> Array:
            rho, theta = pupil_polar(2 * self._n, 2.0)
            rho = np.minimum(rho, 1.0)
            phi = np.zeros_like(rho)
            for j, cj in enumerate(coeffs, start=1):
                if cj != 0.0 and j > 1:
                    phi += cj * zernike(j, rho, theta)
            return self.xp.real(phi)

        return self._const(("layer_phase", coeffs.tobytes()), make)

    def _exc_propagator(self) -> tuple[Array, Array, Array]:
        """Fresnel propagation of the off-conjugate excitation SLM field (ext grid -> pupil)."""

        def make() -> tuple[Array, Array, Array]:
            imp = self.imperfections
            lam_mm = self.params.wavelength_um * 1e-3
            alpha = math.pi * lam_mm * imp.exc_slm_offset_mm / imp.slm_pupil_radius_mm**2
            self._check_chirp(abs(alpha), f"exc_slm_offset_mm={imp.exc_slm_offset_mm}")
            q = np.exp(-1j * alpha * self._u2**2)
            k = _dft(self._u2, self._rs, -1, self._drho)
            h = _dft(self._r, self._u2, +1, 0.25)  # back onto the N pupil grid
            prop = h @ (q[:, None] * k)  # (N, S)
            rho = np.hypot(*np.meshgrid(self._rs, self._rs))
            beam = (rho <= imp.beam_fill).astype(float)
            if imp.beam_waist is not None:  # a Gaussian beam, cut off at beam_fill
                beam = beam * np.exp(-(rho**2) / imp.beam_waist**2)
            xp = self.xp
            return xp.complex(prop), xp.complex(prop.T.copy()), xp.real(beam)

        return self._const("exc_prop", make)

    def _to_layer(self, pupil: Array, sample: Sample) -> Array:
        """Excitation field at the layer (extended pupil coordinates) after crossing it."""
        assert sample.layer_distance_um is not None and sample.layer_rad is not None
        to_layer, _, _ = self._layer_ops(sample.layer_distance_um)
        p2 = _apply(pupil, to_layer, to_layer.T)
        return p2 * self.xp.exp_i(self._layer_phase_ext(sample.layer_rad))
