"""Propagation off the pupil plane: a thin layer above the reflector, an off-conjugate SLM.

Paraxial Fresnel propagation, each step a chirp between two matrix DFTs: focus <-> a layer at
``layer_distance_um`` from the reflector (there and back), and the excitation SLM field over
``exc_slm_offset_mm`` (in SLM space) onto the objective pupil.
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao.optics._grids import Array, _apply, _dft, _Grids
from napari_reflao.optics.pupil import pupil_polar
from napari_reflao.optics.zernike import zernike

if TYPE_CHECKING:
    from napari_reflao.optics.forward import _Plan
    from napari_reflao.optics.parameters import Sample


class _Propagation(_Grids):
    """The Fresnel propagators of a model: a part of :class:`~napari_reflao.optics.ForwardModel`."""

    fft_workers: int | None
    _disk: Array
    _plan: _Plan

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
            xp = self.xp
            return xp.complex(prop), xp.complex(prop.T.copy()), xp.real(self._exc_beam())

        return self._const("exc_prop", make)

    def _exc_beam(self) -> np.ndarray:
        """The excitation beam's amplitude on the SLM grid :attr:`exc_slm_coords` (numpy)."""
        imp = self.imperfections
        rho = np.hypot(*np.meshgrid(self._rs, self._rs))
        beam = (rho <= imp.beam_fill).astype(float)
        if imp.beam_waist is not None:  # a Gaussian beam, cut off at beam_fill
            beam = beam * np.exp(-(rho**2) / imp.beam_waist**2)
        return beam

    def _exc_to_pupil(self, slm_field: Array) -> Array:
        """Excitation field on the objective pupil from the off-conjugate SLM field.

        ``slm_field`` (``(B, S, S)`` on :attr:`exc_slm_coords`) times the beam, Fresnel
        propagated onto the ``N x N`` pupil grid, times the objective aperture. numpy with
        :attr:`fast_transforms`: :meth:`_exc_propagate_fft`; otherwise the matrices of
        :meth:`_exc_propagator`.
        """
        if self.xp.name == "numpy" and self.fast_transforms:
            return self._exc_propagate_fft(slm_field)
        prop, prop_t, beam = self._exc_propagator()
        return _apply(slm_field * beam, prop, prop_t) * self._disk

    def _exc_fft_factors(self) -> tuple[int, int, Array, Array, Array, Array]:
        """Constants of :meth:`_exc_propagate_fft`: ``j0, S``, input, chirp, mid and output factors.

        On the extended grid (``L = 2N`` points, index ``j``) the pupil pitch times the focal
        pitch is ``1/L``, so with ``c = (L - 1)/2`` each matrix of :meth:`_exc_propagator` is an
        ordinary length-``L`` FFT between unit-modulus phases ``exp(+-2 pi i c j / L)``; the
        phases between the forward and inverse FFT cancel and the constants multiply to 1:
        per axis ``out = post * IFFT(q * FFT(pre * x))`` cropped to the pupil (``j = N/2 ..
        3N/2 - 1``). The beam and the x input phase are folded into one ``(S, S)`` factor, the
        x output phase and the y input phase into one ``(S, N)`` factor, the y output phase and
        the aperture into one ``(N, N)`` factor.
        """

        def make() -> tuple[int, int, Array, Array, Array, Array]:
            imp, n = self.imperfections, self._n
            big = 2 * n
            s = self._rs.size
            j0 = round((self._rs[0] - self._r2[0]) / self._drho)
            lam_mm = self.params.wavelength_um * 1e-3
            alpha = math.pi * lam_mm * imp.exc_slm_offset_mm / imp.slm_pupil_radius_mm**2
            self._check_chirp(abs(alpha), f"exc_slm_offset_mm={imp.exc_slm_offset_mm}")
            q = np.exp(-1j * alpha * self._u2**2)
            c = (big - 1) / 2.0
            pre = np.exp(2j * np.pi * c * np.arange(j0, j0 + s) / big)
            post = np.exp(-2j * np.pi * c * np.arange(n // 2, n // 2 + n) / big)
            xp = self.xp
            into = xp.complex(pre[None, :] * self._exc_beam())  # beam, x input phase
            mid = xp.complex(np.outer(pre, post))  # (S, N): y rows in, x columns out
            out = xp.complex(post[:, None] * self._plan.disk)
            return j0, s, xp.complex(q), into, mid, out

        return self._const("exc_fft", make)

    def _exc_propagate_fft(self, slm_field: Array) -> Array:
        """:meth:`_exc_to_pupil` by zero-padded FFTs of length ``2N`` (numpy; exact).

        Two FFTs per axis instead of an ``(N, S)`` matrix product: 2.2x faster at N = 512 on
        one core (13 ms a stack instead of 35 ms, docs/benchmarks.md). A few stacks at a time
        keep the padded buffers small; each stack is transformed on its own rows, so its
        result does not depend on the batch.
        """
        import scipy.fft

        j0, s, q, into, mid, out_f = self._exc_fft_factors()
        n, big = self._n, 2 * self._n
        lo = n // 2
        b = slm_field.shape[0]
        workers = self.fft_workers or (2 if b > 1 else 1)
        dtype = self.xp.cdtype
        out = np.empty((b, n, n), dtype=dtype)
        step = 2
        for k in range(0, b, step):
            m = min(step, b - k)
            # zero-padded input buffers, reused: only their middle blocks are ever written
            buf_x = self._const(("exc_buf_x", m), partial(np.zeros, (m, s, big), dtype))
            buf_y = self._const(("exc_buf_y", m), partial(np.zeros, (m, big, n), dtype))
            np.multiply(slm_field[k : k + m], into, out=buf_x[..., j0 : j0 + s])
            x = scipy.fft.fft(buf_x, axis=-1, workers=workers)
            x *= q
            x = scipy.fft.ifft(x, axis=-1, workers=workers, overwrite_x=True)
            np.multiply(x[..., lo : lo + n], mid, out=buf_y[:, j0 : j0 + s])
            y = scipy.fft.fft(buf_y, axis=-2, workers=workers)
            y *= q[:, None]
            y = scipy.fft.ifft(y, axis=-2, workers=workers, overwrite_x=True)
            np.multiply(y[:, lo : lo + n], out_f, out=out[k : k + m])
        return out

    def _to_layer(self, pupil: Array, sample: Sample) -> Array:
        """Excitation field at the layer (extended pupil coordinates) after crossing it."""
        assert sample.layer_distance_um is not None and sample.layer_rad is not None
        to_layer, _, _ = self._layer_ops(sample.layer_distance_um)
        p2 = _apply(pupil, to_layer, to_layer.T)
        return p2 * self.xp.exp_i(self._layer_phase_ext(sample.layer_rad))
