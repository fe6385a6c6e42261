"""Reflected-focus forward model: SLM phases and a sample -> three camera images.

Scalar Fourier optics on the pixel-centred grids of :mod:`napari_reflao.optics.pupil`.
Focusing and collection both use the kernel ``exp(-2 pi i rho . x)`` (``x`` in ``lambda/NA``),
so a mirror returns the excitation pupil point-inverted, ``P_ret(rho) = P_exc(-rho)``, without
being told to. Every transform is a separable matrix DFT (exact for any output sampling); the
full-period focal grid has ``2N`` samples at pitch 1/4 ``lambda/NA`` and period ``N/2``.

Light path, in order:

1. Excitation SLM half: Zernike pattern on the SLM, mapped onto the objective pupil through its
   :class:`~napari_reflao.optics.pupil.Registration`; if the SLM is off-conjugate, Fresnel
   propagation over ``exc_slm_offset_mm`` (in SLM space) before the objective aperture.
2. Sample, excitation pass: pupil-plane sample phase, mirror defocus, and optionally a thin layer
   at distance ``L`` above the reflector (paraxial Fresnel propagation focus <-> layer).
3. Reflector: mirror (coherent, inverting), point guide star (a spherical wave with the
   excitation amplitude at the star), or a bead (incoherent emission ``|E_exc|^(2p)``).
4. Return pass through the layer and the sample, detection SLM half (its own registration).
5. Pinhole (circ filter in the focal plane of the return path), camera planes
   ``|F{P_ret exp(i delta_k Z_4)}|^2``, photon and read noise, 8-bit.

Intensities are normalised so the unaberrated in-focus peak on the optical axis is 1.
The model's parts: its grids and DFTs (``_grids``), the Fresnel propagators (``_propagation``),
the pinhole and cameras (``_cameras``) and its memory estimate (``_memory``).
"""

from __future__ import annotations

import copy
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from napari_reflao.optics._backend import make_backend
from napari_reflao.optics._cameras import _Cameras
from napari_reflao.optics._grids import Array, PhaseStepError, _apply, _dft, max_phase_step
from napari_reflao.optics._memory import (
    InsufficientMemoryError,
    _estimate_memory_bytes,
    available_memory_bytes,
    check_memory_fits,
)
from napari_reflao.optics._propagation import _Propagation
from napari_reflao.optics.parameters import CameraModel, Imperfections, OpticalParams, Sample
from napari_reflao.optics.pupil import mirror_defocus_phase, pupil_coordinates, pupil_polar
from napari_reflao.optics.zernike import phase_map, zernike

__all__ = [
    "ForwardModel",
    "InsufficientMemoryError",
    "PhaseStepError",
    "available_memory_bytes",
    "max_phase_step",
]


@dataclass
class _Plan:
    """numpy constants of one model (converted once to the backend)."""

    disk: np.ndarray  # (N, N) float aperture of the objective
    basis_exc: np.ndarray  # (J, N*N) or (J, 4N^2) SLM excitation pattern seen on the pupil
    basis_det: np.ndarray  # (J, N*N)
    cam_t: np.ndarray  # (N, P*M) right factors of the camera DFTs, planes side by side
    cam_l: np.ndarray  # (P, M, N) left factors
    i0: float  # unaberrated on-axis focal intensity (normalisation)
    e0: float  # unaberrated on-axis focal amplitude
    step_exc: np.ndarray  # (J,) largest neighbour-pixel step of each excitation SLM mode
    step_det: np.ndarray  # (J,) same for the detection half
    # (S, S) / (N, N) bool: where each half's grid meets its pixels (None: no SLMWindow); the
    # sampling check skips the pairs across the edge, a real discontinuity
    on_exc: np.ndarray | None = None
    on_det: np.ndarray | None = None


class ForwardModel(_Propagation, _Cameras):
    """The reflected-light microscope as a batched function of SLM coefficients.

    Parameters
    ----------
    params
        Optics and camera sampling.
    imperfections
        Symmetry-breaking effects of the instrument (default: :meth:`Imperfections.typical`).
    n_modes
        Number of Zernike modes ``J`` per SLM half (``Z_1 .. Z_J``, radians).
    backend
        ``"numpy"`` (reference) or ``"torch"`` (batched, CPU or GPU).
    precision
        ``"double"`` or ``"single"``; defaults: numpy double, torch single.
    device
        torch device (``"cpu"``, ``"cuda"``...); torch only.
    check_sampling
        Refuse phases that change by more than pi between neighbouring pupil pixels.

    Raises
    ------
    InsufficientMemoryError
        Before allocating anything, when the model and one stack would need more memory than
        this machine has free (:meth:`estimate_memory_bytes`, :func:`available_memory_bytes`);
        the message gives the estimate and the largest ``pupil_size_px`` that fits.

    Notes
    -----
    All coefficient arguments are ``(J,)`` or ``(B, J)`` arrays in radians; shorter vectors are
    zero-padded to ``J``. Outputs carry a leading batch axis when the input had one.
    """

    def __init__(
        self,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        n_modes: int = 28,
        *,
        backend: str = "numpy",
        precision: str | None = None,
        device: Any = None,
        check_sampling: bool = True,
    ) -> None:
        if not isinstance(n_modes, (int, np.integer)) or n_modes < 1:
            raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
        self.params = params if params is not None else OpticalParams()
        self.imperfections = imperfections if imperfections is not None else Imperfections.typical()
        self.n_modes = int(n_modes)
        self.check_sampling = check_sampling
        self.xp = make_backend(backend, precision, device)
        self._check_memory()
        self._set_grids()
        self._plan = self._make_plan()
        xp = self.xp
        self._disk = xp.real(self._plan.disk)
        self._basis_exc = xp.real(self._plan.basis_exc)
        self._basis_det = xp.real(self._plan.basis_det)
        self._cam_t = xp.complex(self._plan.cam_t)
        self._cam_lt = xp.complex(np.ascontiguousarray(self._plan.cam_l.transpose(0, 2, 1)))
        #: FFT threads per camera transform; ``None``: 2 for a batch, 1 for a single stack
        self.fft_workers: int | None = None

    def copy_for_thread(self) -> ForwardModel:
        """A model for another thread: the same optics, sharing this one's read-only constants.

        The grids, SLM bases and plan (about 230 MiB and 2 s to make at N = 512, 28 modes) are
        shared; the memo of work buffers and lazily made constants is the copy's own, so the
        two models can render at once. Renders exactly what this model renders.
        """
        other = copy.copy(self)
        other._cache = OrderedDict()
        return other

    # ------------------------------------------------------------------ memory
    @staticmethod
    def estimate_memory_bytes(
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        n_modes: int = 28,
        batch: int = 1,
    ) -> int:
        """Approximate peak memory (bytes) of a model and ``batch`` stacks rendered at once.

        Computed from the sizes alone, before anything is allocated: about
        ``(8 (J (2 + a) + 4) + 16 (8 + 17 B)) N^2`` bytes for an ``N``-pixel pupil grid, ``J``
        modes and a batch of ``B`` (``a = 1``; 1.56 with an off-conjugate excitation SLM, whose
        basis lives on the larger beam grid). Typical imperfections, 28 modes, one stack:
        ~25 MiB at N = 128, ~320 MiB at N = 512, ~11 TiB at N = 100000.

        Parameters
        ----------
        params, imperfections, n_modes
            As for :class:`ForwardModel` (defaults: the default optics, typical
            imperfections, 28 modes).
        batch
            Stacks rendered in one call (a dataset's batch size).
        """
        return _estimate_memory_bytes(
            params if params is not None else OpticalParams(),
            imperfections if imperfections is not None else Imperfections.typical(),
            n_modes,
            batch,
        )

    def memory_bytes(self, batch: int = 1) -> int:
        """Approximate peak memory (bytes) of this model rendering ``batch`` stacks at once.

        See :meth:`estimate_memory_bytes`; a caller that renders large batches (a dataset)
        can compare ``memory_bytes(batch_size)`` with :func:`available_memory_bytes`.
        """
        return _estimate_memory_bytes(
            self.params, self.imperfections, self.n_modes, batch, self._copy_bytes()
        )

    def _copy_bytes(self) -> int:
        """Bytes per basis value the backend keeps besides the numpy plan (0: none)."""
        single = getattr(self.xp, "precision", "double") == "single"
        if self.xp.name == "numpy" and not single:
            return 0
        return 4 if single else 8

    def _check_memory(self) -> None:
        """Refuse, before allocating, a model that cannot fit in the free memory."""
        check_memory_fits(self.params, self.imperfections, self.n_modes, self._copy_bytes())

    # ------------------------------------------------------------------ constants
    @staticmethod
    def _window_mask(reg: Any, coords: np.ndarray, window: Any) -> np.ndarray | None:
        """``(S, S)`` bool: where the grid ``coords`` meets the half's pixels, or None."""
        if window is None:
            return None
        x, y = np.meshgrid(coords, coords)
        inside: np.ndarray = window.inside(*reg.to_slm(x, y))
        return inside

    def _slm_basis(self, reg: Any, coords: np.ndarray) -> np.ndarray:
        x, y = np.meshgrid(coords, coords)
        size = coords.size
        xs, ys = reg.to_slm(x, y)
        # Beyond its pupil circle the SLM pattern holds its rim value (rho clamped to 1): the
        # displayed phase is continuous, and the objective aperture selects what is used.
        rho, theta = np.minimum(np.hypot(xs, ys), 1.0), np.arctan2(ys, xs)
        out = np.zeros((self.n_modes, size * size))
        for j in range(2, self.n_modes + 1):  # piston is invisible; keep it out
            out[j - 1] = zernike(j, rho, theta).ravel()
        return out

    def _make_plan(self) -> _Plan:
        imp, n = self.imperfections, self._n
        disk = self._mask.astype(float)
        exc_coords = self._rs if imp.exc_slm_offset_mm != 0.0 else self._r
        basis_exc = self._slm_basis(imp.exc_registration, exc_coords)
        if imp.exc_slm_offset_mm == 0.0:
            basis_exc = basis_exc * disk.ravel()
        basis_det = self._slm_basis(imp.det_registration, self._r) * disk.ravel()
        e0 = float(disk.sum() * self._drho**2)
        cam_t, cam_l = self._camera_dfts(e0)
        steps = np.array([max_phase_step(b.reshape(n, n), self._mask) for b in basis_det])
        if basis_exc.shape[1] == n * n:
            steps_exc = np.array([max_phase_step(b.reshape(n, n), self._mask) for b in basis_exc])
        else:
            s = self._rs.size
            m2 = np.hypot(*np.meshgrid(self._rs, self._rs)) <= imp.beam_fill
            steps_exc = np.array([max_phase_step(b.reshape(s, s), m2) for b in basis_exc])
        # Beyond a half's pixels the light meets no pattern (phase 0): a real edge, so the
        # sampling rule above is judged on the pattern itself
        on_exc = self._window_mask(imp.exc_registration, exc_coords, imp.exc_window)
        on_det = self._window_mask(imp.det_registration, self._r, imp.det_window)
        if on_exc is not None:
            basis_exc = basis_exc * on_exc.ravel()
        if on_det is not None:
            basis_det = basis_det * on_det.ravel()
        return _Plan(disk, basis_exc, basis_det, cam_t, cam_l, e0**2, e0, steps_exc, steps,
                     on_exc, on_det)

    # ------------------------------------------------------------------ inputs
    def _coeffs(self, c: Any, name: str) -> tuple[Array, bool]:
        if c is None:
            c = np.zeros(self.n_modes)
        xp = self.xp
        a = xp.from_user(c)
        batched = a.ndim == 2
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2:
            raise ValueError(f"{name} must have shape (J,) or (B, J), got {tuple(a.shape)}")
        j = a.shape[-1]
        if j > self.n_modes:
            raise ValueError(
                f"{name} has {j} modes but the model has n_modes={self.n_modes}; "
                "build the ForwardModel with more modes"
            )
        if not xp.isfinite_all(a):
            raise ValueError(f"{name} contains NaN or inf; coefficients must be finite radians")
        if j < self.n_modes:
            pad = xp.real(np.zeros((a.shape[0], self.n_modes - j)))
            a = xp.concat([a, pad], axis=1)
        return a, batched

    def _sample_phase(self, coeffs: np.ndarray | None) -> np.ndarray:
        if coeffs is None:
            return np.zeros((self._n, self._n))
        c = np.asarray(coeffs, dtype=float).copy()
        c[0] = 0.0
        return np.asarray(phase_map(c, self._n))

    def _pupil_phases(self, sample: Sample) -> tuple[Array, Array]:
        """Pupil-plane sample phases (exc, return pass): sample, mirror defocus, pupil layer."""
        key = (
            "sample_phase",
            sample.mirror_z_um,
            None if sample.exc_rad is None else sample.exc_rad.tobytes(),
            None if sample.det_rad is None else sample.det_rad.tobytes(),
            None if sample.layer_rad is None else sample.layer_rad.tobytes(),
            sample.has_finite_layer,
        )

        def make() -> tuple[Array, Array]:
            p = self.params
            rho = pupil_polar(self._n)[0]
            z = mirror_defocus_phase(rho, sample.mirror_z_um, p.wavelength_um, p.na, p.n_immersion)
            z = z * self._mask
            pe = self._sample_phase(sample.exc_rad) + z
            pd = self._sample_phase(sample.det_rad) + z
            if sample.layer_rad is not None and not sample.has_finite_layer:
                lay = self._sample_phase(sample.layer_rad)
                pe, pd = pe + lay, pd + lay
            if self.check_sampling:
                for what, ph in (("sample excitation phase", pe), ("sample return phase", pd)):
                    step = max_phase_step(ph, self._mask)
                    if step >= math.pi:
                        raise PhaseStepError(
                            f"{what} changes by {step:.2f} rad between pupil pixels (limit pi); "
                            f"increase pupil_size_px above {self._n} or reduce the aberration"
                        )
            return self.xp.real(pe), self.xp.real(pd)

        return self._const(key, make)

    def _check_step(
        self, phi: Array, size: int, what: str, coeffs: Array | None = None, steps: Any = None,
        on_pixels: np.ndarray | None = None,
    ) -> None:
        if not self.check_sampling:
            return
        xp = self.xp
        if coeffs is not None:
            # sum_j |c_j| max|dZ_j| bounds each sample's step from above: most samples pass on
            # this alone, and only the others get the exact check
            bound = xp.to_numpy(abs(coeffs)) @ steps
            suspect = np.flatnonzero(bound >= math.pi)
            if suspect.size == 0:
                return
            phi = phi[xp.real(suspect).long() if xp.name == "torch" else suspect]
        ph = phi.reshape(phi.shape[0], size, size)
        if size == self._n:
            mask = self._mask
        else:
            mask = np.hypot(*np.meshgrid(self._rs, self._rs)) <= self.imperfections.beam_fill
        if on_pixels is not None:  # not across a half's edge (SLMWindow): a real step
            mask = mask & on_pixels
        mx = xp.real(mask[:, 1:] & mask[:, :-1])
        my = xp.real(mask[1:, :] & mask[:-1, :])
        sx = xp.amax(abs(ph[..., :, 1:] - ph[..., :, :-1]) * mx, axis=(-2, -1))
        sy = xp.amax(abs(ph[..., 1:, :] - ph[..., :-1, :]) * my, axis=(-2, -1))
        worst = float(max(xp.to_numpy(sx).max(), xp.to_numpy(sy).max()))
        if worst >= math.pi:
            raise PhaseStepError(
                f"{what} changes by {worst:.2f} rad between neighbouring pupil pixels (limit pi): "
                f"increase pupil_size_px above {self._n} or reduce the coefficients"
            )

    # ------------------------------------------------------------------ physics
    def slm_phase(self, coefficients: Any, half: str = "exc") -> Array:
        """SLM pattern of one half on the grid where it acts (radians, ``(B, S, S)``).

        The detection half and a conjugate excitation half: the ``N x N`` objective pupil grid.
        An off-conjugate excitation half: the SLM-plane grid :attr:`exc_slm_coords` (the beam).
        The half's registration on the pupil is included.
        """
        if half not in ("exc", "det"):
            raise ValueError(f"half must be 'exc' or 'det', got {half!r}")
        c, _ = self._coeffs(coefficients, f"{half}_rad")
        basis = self._basis_exc if half == "exc" else self._basis_det
        size = round(math.sqrt(basis.shape[1]))
        phi = c @ basis
        plan = self._plan
        steps = plan.step_exc if half == "exc" else plan.step_det
        self._check_step(
            phi, size, f"{'excitation' if half == 'exc' else 'detection'} SLM phase", c, steps,
            plan.on_exc if half == "exc" else plan.on_det,
        )
        return phi.reshape(c.shape[0], size, size)

    def slm_field(self, coefficients: Any, half: str = "exc") -> Array:
        """Complex reflectance ``exp(i phi)`` of an SLM half on its grid (see :meth:`slm_phase`)."""
        return self.xp.exp_i(self.slm_phase(coefficients, half))

    def _field_input(self, field: Any, size: int, name: str) -> Array:
        xp = self.xp
        if xp.name == "torch" and isinstance(field, xp.torch.Tensor):
            a = field.to(dtype=xp.cdtype, device=xp.device)
        else:
            a = xp.complex(np.asarray(field))
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3 or tuple(a.shape[-2:]) != (size, size):
            raise ValueError(
                f"{name} must have shape ({size}, {size}) or (B, {size}, {size}), "
                f"got {tuple(a.shape)}"
            )
        if not xp.isfinite_all(a.real) or not xp.isfinite_all(a.imag):
            raise ValueError(f"{name} contains NaN or inf")
        return a

    def excitation_pupil(self, exc_rad: Any, sample: Sample | None = None) -> Array:
        """Complex excitation field in the objective pupil, ``(B, N, N)``.

        Includes the excitation SLM half (registration, off-conjugate propagation), the
        objective aperture, the pupil-plane sample phase of the excitation pass and the
        mirror defocus. A finite-distance layer is not included (it is not in the pupil).
        """
        return self._exc_pupil(self.slm_field(exc_rad, "exc"), sample)

    def excitation_pupil_from_field(self, exc_field: Any, sample: Sample | None = None) -> Array:
        """Like :meth:`excitation_pupil`, from the excitation SLM field on :attr:`exc_slm_coords`.

        This is how a simulated bench feeds the pixels actually displayed on an SLM.
        """
        size = self.exc_slm_coords.size
        return self._exc_pupil(self._field_input(exc_field, size, "exc_field"), sample)

    def _exc_pupil(self, slm_field: Array, sample: Sample | None) -> Array:
        sample = sample if sample is not None else Sample()
        xp = self.xp
        static = self._static_field("exc")
        if static is not None:
            slm_field = slm_field * static
        if self.imperfections.exc_slm_offset_mm != 0.0:
            pupil = self._exc_to_pupil(slm_field)
        else:
            pupil = slm_field * self._pupil_beam()
        pe, _ = self._pupil_phases(sample)
        return pupil * xp.exp_i(pe)

    def _pupil_beam(self) -> Array:
        """The excitation beam's amplitude on the pupil grid (a conjugate SLM), aperture in."""
        waist = self.imperfections.beam_waist
        if waist is None:
            return self._disk

        def make() -> Array:
            rho = pupil_polar(self._n)[0]
            return self.xp.real(np.exp(-(rho**2) / waist**2) * self._mask)

        return self._const(("pupil_beam", waist), make)

    def _static_field(self, half: str) -> Array | None:
        """``exp(i phi)`` of a path's static aberration on the grid where it acts, or None.

        The excitation beam's on the excitation SLM grid (:attr:`exc_slm_coords`), the camera
        arm's on the pupil grid; both over the objective pupil (rim value held beyond it).
        """
        imp = self.imperfections
        coeffs = imp.exc_static_rad if half == "exc" else imp.det_static_rad
        if not coeffs:
            return None
        coords = self.exc_slm_coords if half == "exc" else self._r

        def make() -> Array:
            x, y = np.meshgrid(coords, coords)
            rho, theta = np.minimum(np.hypot(x, y), 1.0), np.arctan2(y, x)
            phi = np.zeros_like(rho)
            for j, c in enumerate(coeffs, start=1):
                if c != 0.0 and j > 1:
                    phi += c * zernike(j, rho, theta)
            return self.xp.exp_i(self.xp.real(phi))

        return self._const(("static", half, coeffs), make)

    def excitation_field(
        self, exc_rad: Any, sample: Sample | None = None, coords: np.ndarray | None = None
    ) -> Array:
        """Complex excitation field at the reflector plane, normalised to the unaberrated peak.

        Parameters
        ----------
        exc_rad
            Excitation SLM coefficients, radians, ``(J,)`` or ``(B, J)``.
        sample
            The sample (a finite-distance layer is propagated through).
        coords
            1-D focal coordinates (``lambda/NA``) of a square output grid; default the
            full-period grid (``2N`` samples at pitch 1/4, period ``N/2``).

        Returns
        -------
        (B, M, M) complex; ``|E|^2 = 1`` at the unaberrated focus.
        """
        sample = sample if sample is not None else Sample()
        return self._focus_from_pupil(self.excitation_pupil(exc_rad, sample), sample, coords)

    def excitation_field_from_field(
        self, exc_field: Any, sample: Sample | None = None, coords: np.ndarray | None = None
    ) -> Array:
        """Like :meth:`excitation_field`, from the excitation SLM field on :attr:`exc_slm_coords`.

        What a simulated bench uses to render the two-photon focus of the pixels actually
        displayed (the SLM reflectance sampled on the excitation grid, as for
        :meth:`excitation_pupil_from_field`).

        Returns
        -------
        (B, M, M) complex
            Normalised to the unaberrated peak (``|E|^2 = 1``); default the full-period grid.
        """
        sample = sample if sample is not None else Sample()
        pupil = self.excitation_pupil_from_field(exc_field, sample)
        return self._focus_from_pupil(pupil, sample, coords)

    def _focus_from_pupil(self, pupil: Array, sample: Sample, coords: np.ndarray | None) -> Array:
        xp = self.xp
        u = self._u2 if coords is None else np.asarray(coords, dtype=float)
        e0 = self._plan.e0
        if sample.has_finite_layer:
            assert sample.layer_distance_um is not None
            p2 = self._to_layer(pupil, sample)
            dist = float(sample.layer_distance_um)

            def make() -> tuple[Array, Array]:
                alpha = self._chirp_coefficient(dist)
                k = np.exp(1j * alpha * u**2)[:, None] * _dft(u, self._r2, -1, self._drho)
                return xp.complex(k), xp.complex(k.T.copy())

            kl, kr = self._const(("exc_field_layer", dist, u.tobytes()), make)
            return _apply(p2, kl, kr) / e0

        def make_plain() -> tuple[Array, Array]:
            d = _dft(u, self._r, -1, self._drho)
            return xp.complex(d), xp.complex(d.T.copy())

        dl, dr = self._const(("exc_field", u.tobytes()), make_plain)
        return _apply(pupil, dl, dr) / e0

    def excitation_on_axis(
        self, exc_rad: Any, sample: Sample | None = None, at_um: tuple[float, float] = (0.0, 0.0)
    ) -> Array:
        """Excitation field (normalised) at one point ``at_um`` (micrometres), shape ``(B,)``."""
        sample = sample if sample is not None else Sample()
        return self._field_at(self.excitation_pupil(exc_rad, sample), sample, at_um)

    def _field_at(self, pupil: Array, sample: Sample, at_um: tuple[float, float]) -> Array:
        lam = self.params.lambda_over_na_um
        xs = np.array([at_um[0] / lam])
        ys = np.array([at_um[1] / lam])
        xp = self.xp
        if sample.has_finite_layer:
            assert sample.layer_distance_um is not None
            p2 = self._to_layer(pupil, sample)
            alpha = self._chirp_coefficient(sample.layer_distance_um)
            cx = _dft(xs, self._r2, -1, self._drho) * np.exp(1j * alpha * xs[:, None] ** 2)
            cy = _dft(ys, self._r2, -1, self._drho) * np.exp(1j * alpha * ys[:, None] ** 2)
            field = _apply(p2, xp.complex(cy), xp.complex(cx.T.copy()))
        else:
            cx = _dft(xs, self._r, -1, self._drho)
            cy = _dft(ys, self._r, -1, self._drho)
            field = _apply(pupil, xp.complex(cy), xp.complex(cx.T.copy()))
        return field[..., 0, 0] / self._plan.e0

    def return_pupil(self, exc_rad: Any, det_rad: Any, sample: Sample | None = None) -> Array:
        """Complex return field in the objective pupil after the detection SLM, ``(B, N, N)``.

        For a mirror, ``P_exc(-rho)`` (through the layer when there is one); for a point guide
        star, a spherical wave carrying the excitation amplitude at the star. Not defined for
        an incoherent bead (use :meth:`intensity_stack`).
        """
        sample = sample if sample is not None else Sample()
        if sample.reflector == "bead":
            raise ValueError("an incoherent bead has no return pupil field; use intensity_stack")
        return self._return_pupil(
            self.excitation_pupil(exc_rad, sample), self.slm_field(det_rad, "det"), sample
        )

    def _return_pupil(self, pupil: Array, det_field: Array, sample: Sample) -> Array:
        xp = self.xp
        n = self._n
        _, pd = self._pupil_phases(sample)
        if sample.reflector == "mirror":
            if sample.has_finite_layer:
                assert sample.layer_distance_um is not None and sample.layer_rad is not None
                _, bounce, from_layer = self._layer_ops(sample.layer_distance_um)
                p2 = self._to_layer(pupil, sample)
                q2 = _apply(p2, bounce, bounce.T) * xp.exp_i(
                    self._layer_phase_ext(sample.layer_rad)
                )
                ret = _apply(q2, from_layer, from_layer.T)
            else:
                ret = xp.flip2(pupil)
        else:  # point guide star
            amp = self._field_at(pupil, sample, sample.guide_star_um)
            lam = self.params.lambda_over_na_um
            x0, y0 = sample.guide_star_um[0] / lam, sample.guide_star_um[1] / lam
            if sample.has_finite_layer:
                assert sample.layer_distance_um is not None and sample.layer_rad is not None
                _, _, from_layer = self._layer_ops(sample.layer_distance_um)
                alpha = self._chirp_coefficient(sample.layer_distance_um)
                x2, y2 = pupil_coordinates(2 * n, 2.0)
                wave = np.exp(1j * alpha * (x0**2 + y0**2)) * np.exp(
                    -2j * np.pi * (x2 * x0 + y2 * y0)
                )
                q2 = xp.complex(wave) * xp.exp_i(self._layer_phase_ext(sample.layer_rad))
                ret = _apply(q2, from_layer, from_layer.T) * amp[:, None, None]
            else:
                x, y = pupil_coordinates(n)
                wave = xp.complex(np.exp(-2j * np.pi * (x * x0 + y * y0)))
                ret = wave[None] * amp[:, None, None]
        ret = ret * (self._disk * xp.exp_i(pd)) * det_field  # one pass less over the batch
        static = self._static_field("det")
        return ret if static is None else ret * static

    def detection_psf(self, det_rad: Any, sample: Sample | None = None) -> Array:
        """Incoherent detection PSF at each camera plane (normalised), ``(B, P, M, M)``.

        The PSF of a point emitter on the axis, through the return-pass sample aberration (a
        layer acts as its pupil-plane phase here: isoplanatic approximation) and the detection
        SLM half.
        """
        sample = sample if sample is not None else Sample()
        return self._detection_psf(self.slm_field(det_rad, "det"), sample)

    def _detection_psf(self, det_field: Array, sample: Sample) -> Array:
        xp = self.xp
        _, pd = self._pupil_phases(sample)
        if sample.has_finite_layer:
            pd = pd + self._layer_pupil_phase(sample)
        pupil = self._disk * xp.exp_i(pd) * det_field
        static = self._static_field("det")
        return self._camera_intensity(pupil if static is None else pupil * static)

    def _layer_pupil_phase(self, sample: Sample) -> Array:
        """A finite-distance layer's phase on the pupil grid (the isoplanatic return of a bead)."""
        assert sample.layer_rad is not None
        return self.xp.real(self._sample_phase(sample.layer_rad))

    def intensity_stack(self, exc_rad: Any, det_rad: Any, sample: Sample | None = None) -> Array:
        """Noise-free camera intensities ``(B, P, M, M)`` (or ``(P, M, M)`` for 1-D inputs).

        Normalised so the unaberrated in-focus reflected peak is 1. numpy: a batch whose
        excitation is zero throughout (a ``"detection"`` dataset) has its excitation computed
        once -- the same numbers bit for bit (a zero phase is exactly zero however the batch is
        cut), without its cost per stack.
        """
        exc, batched_e = self._coeffs(exc_rad, "exc_rad")
        det, batched_d = self._coeffs(det_rad, "det_rad")
        b = exc.shape[0]
        if self.xp.name == "numpy" and b > 1 and det.shape[0] == b and not np.any(exc):
            exc_rad = exc[:1]  # broadcast over the detection batch by _return_pupil
        out = self._intensity(
            self.excitation_pupil(exc_rad, sample), self.slm_field(det_rad, "det"), sample
        )
        return out if (batched_e or batched_d) else out[0]

    def intensity_stack_from_fields(
        self, exc_field: Any, det_field: Any, sample: Sample | None = None
    ) -> Array:
        """Camera intensities ``(B, P, M, M)`` from SLM fields rather than coefficients.

        ``exc_field`` lives on :attr:`exc_slm_coords`, ``det_field`` on the ``N x N`` pupil grid
        (complex reflectances ``exp(i phi)`` sampled from the displayed SLM pixels).
        """
        exc = self.excitation_pupil_from_field(exc_field, sample)
        det = self._field_input(det_field, self._n, "det_field")
        return self._intensity(exc, det, sample)

    def _intensity(self, exc_pupil: Array, det_field: Array, sample: Sample | None) -> Array:
        sample = sample if sample is not None else Sample()
        b_exc, b_det = exc_pupil.shape[0], det_field.shape[0]
        if b_exc != b_det and 1 not in (b_exc, b_det):
            raise ValueError(f"excitation and detection batch sizes differ: {b_exc} vs {b_det}")
        if sample.reflector == "bead":
            return self._bead_stack(exc_pupil, det_field, sample)
        return self._camera_intensity(self._return_pupil(exc_pupil, det_field, sample))

    def _bead_stack(self, exc_pupil: Array, det_field: Array, sample: Sample) -> Array:
        xp = self.xp
        p = self.params
        lam = p.lambda_over_na_um
        e = self._focus_from_pupil(exc_pupil, sample, self._ucam)
        x, y = np.meshgrid(self._ucam * lam, self._ucam * lam)
        gx, gy = sample.guide_star_um
        disk = (np.hypot(x - gx, y - gy) <= sample.bead_diameter_um / 2.0).astype(float)
        if disk.sum() == 0:  # bead smaller than a pixel: the nearest pixel
            disk[np.unravel_index(np.argmin(np.hypot(x - gx, y - gy)), disk.shape)] = 1.0
        disk /= disk.sum()
        emission = xp.real(disk) * xp.abs2(e) ** sample.emission_order  # (B, M, M)
        psf = self._detection_psf(det_field, sample)  # (B, P, M, M)
        return xp.fftconv_same(emission[:, None], psf)

    def stacks(
        self,
        exc_rad: Any,
        det_rad: Any,
        sample: Sample | None = None,
        camera: CameraModel | None = None,
        rng: Any = None,
    ) -> Array:
        """8-bit focus stacks ``(B, P, M, M)`` (``(P, M, M)`` for 1-D inputs) from coefficients."""
        return self.render(self.intensity_stack(exc_rad, det_rad, sample), camera, rng)

    def describe(self) -> dict[str, Any]:
        """Plain-data summary of the model (for metadata and reports)."""
        from napari_reflao.optics.parameters import optical_params_plain

        return {
            "params": optical_params_plain(self.params),
            "imperfections": self.imperfections.to_plain(),
            "n_modes": self.n_modes,
            "backend": self.xp.name,
            "precision": self.xp.precision,
        }
