"""The reflected focus stack as a differentiable (torch autograd) function of every coefficient.

:class:`DifferentiableModel` is the :class:`~napari_reflao.optics.ForwardModel` on the torch
backend -- the same code, the same physics (pupil, both SLM halves with their registrations,
the off-conjugate excitation SLM, the sample in both passes, a layer at a distance with its
Fresnel chirp, mirror / point guide star / bead reflectors, any camera planes and sampling) --
with the sample's aberrations taken as tensors instead of the constants a
:class:`~napari_reflao.optics.Sample` holds. Gradients flow to the SLM coefficients and to the
sample's excitation, return and layer coefficients alike, so a stack can be *fitted*: what
:mod:`napari_reflao.correction` does to refine a network's estimate.

It also carries what a fit needs besides the optics: several axial positions of the reflector in
one batch (the paper's stacks at -2, 0, +2 um) and the camera's exposure scale and dark pedestal
(:meth:`DifferentiableModel.counts`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics.forward import ForwardModel
from napari_reflao.optics.pupil import mirror_defocus_phase, pupil_polar
from napari_reflao.optics.zernike import zernike, zernike_basis

if TYPE_CHECKING:
    from collections.abc import Sequence

    from napari_reflao.optics.parameters import Imperfections, OpticalParams, Sample

__all__ = ["DifferentiableModel"]


class DifferentiableModel(ForwardModel):
    """:class:`~napari_reflao.optics.ForwardModel` with differentiable sample aberrations.

    Parameters
    ----------
    params, imperfections, n_modes
        As for :class:`~napari_reflao.optics.ForwardModel` (``n_modes``: ``J`` per path).
    device
        torch device (``"cpu"``, ``"cuda"`` ...).
    precision
        ``"single"`` (default: float32 / complex64) or ``"double"`` (for gradient checks).

    Notes
    -----
    The phase-step rule is not applied (a fit explores coefficients freely; the caller checks
    what it will display). Every coefficient is in radians, Noll ``Z_1 .. Z_J``, piston ignored.
    """

    def __init__(
        self,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        n_modes: int = 28,
        *,
        device: Any = None,
        precision: str = "single",
    ) -> None:
        super().__init__(params, imperfections, n_modes, backend="torch", precision=precision,
                         device=device, check_sampling=False)
        n = self._n
        basis = np.array(zernike_basis(self.n_modes, n))  # zero outside the disk, as phase_map
        basis[0] = 0.0  # piston is invisible
        self._zern = self.xp.real(basis.reshape(self.n_modes, n * n))
        rho, theta = pupil_polar(2 * n, 2.0)
        rho = np.minimum(rho, 1.0)  # beyond the pupil edge held at its rim value
        ext = np.zeros((self.n_modes, 4 * n * n))
        for j in range(2, self.n_modes + 1):
            ext[j - 1] = zernike(j, rho, theta).ravel()
        self._zern_ext = self.xp.real(ext)
        self._active: dict[str, Any] | None = None
        self.fft_cameras = True  # the pruned FFT where the grid allows: ~5x the matrix DFT

    @property
    def torch(self) -> Any:
        """The torch module (for callers that build tensors for this model)."""
        return self.xp.torch

    def tensor(self, a: Any) -> Any:
        """``a`` as a real tensor of this model's dtype and device (no gradient)."""
        return self.xp.from_user(np.asarray(a, dtype=float) if not hasattr(a, "detach") else a)

    # ------------------------------------------------------------------ inputs
    def _modes(self, c: Any, name: str) -> Any:
        """``(J,)`` or ``(B, J)`` coefficients as a ``(B, J)`` tensor, zero-padded to ``J``."""
        torch = self.xp.torch
        t = self.xp.from_user(c) if isinstance(c, torch.Tensor) else self.tensor(c)
        if t.ndim == 1:
            t = t[None]
        if t.ndim != 2 or t.shape[-1] > self.n_modes:
            raise ValueError(
                f"{name} must have shape (J,) or (B, J) with J <= {self.n_modes}, "
                f"got {tuple(t.shape)}"
            )
        if t.shape[-1] < self.n_modes:
            pad = torch.zeros((t.shape[0], self.n_modes - t.shape[-1]), dtype=t.dtype,
                              device=t.device)
            t = torch.cat([t, pad], dim=1)
        return t

    def _phase(self, c: Any, basis: Any, size: int) -> Any:
        """Phase ``(B, size, size)`` of coefficients on a basis ``(J, size^2)``."""
        return (c @ basis).reshape(c.shape[0], size, size)

    # ------------------------------------------------------------------ the stack
    def intensity(
        self,
        sample: Sample,
        *,
        exc_slm_rad: Any = None,
        det_slm_rad: Any = None,
        exc_rad: Any = None,
        det_rad: Any = None,
        layer_rad: Any = None,
        mirror_z_um: Sequence[float] | None = None,
    ) -> Any:
        """Noise-free camera intensities ``(B, P, M, M)``, differentiable in every coefficient.

        Parameters
        ----------
        sample
            The reflector and its geometry (``reflector``, ``mirror_z_um``,
            ``layer_distance_um``, ``guide_star_um``, bead size and emission order); its
            coefficient fields are used where the matching argument below is ``None``.
        exc_slm_rad, det_slm_rad
            What each SLM half displays (radians, ``(J,)`` or ``(B, J)``; ``None`` flat).
        exc_rad, det_rad
            Pupil-plane sample aberration of the excitation and the return pass (radians).
        layer_rad
            The layer's phase (radians, pupil coordinates of the on-axis focus), crossed by both
            passes: at ``sample.layer_distance_um`` from the reflector, or in the pupil when that
            is ``None``.
        mirror_z_um
            Axial offsets of the reflector (micrometres), one per batch entry (e.g. the
            stacks at -2, 0, +2 um); default ``sample.mirror_z_um`` for all.

        Returns
        -------
        torch.Tensor
            ``(B, P, M, M)`` intensities normalised to the unaberrated in-focus peak; ``B`` is
            the broadcast batch of the arguments and of ``mirror_z_um``. Equal to
            :meth:`ForwardModel.intensity_stack` for the same inputs.
        """
        geometry, active, exc, det = self._light(sample, exc_slm_rad, det_slm_rad, exc_rad,
                                                 det_rad, layer_rad, mirror_z_um)
        self._active = active
        try:
            return self._intensity(self._exc_pupil(exc, geometry), det, geometry)
        finally:
            self._active = None

    def return_field(
        self,
        sample: Sample,
        *,
        exc_slm_rad: Any = None,
        det_slm_rad: Any = None,
        exc_rad: Any = None,
        det_rad: Any = None,
        layer_rad: Any = None,
        mirror_z_um: Sequence[float] | None = None,
    ) -> Any:
        """Complex return field in the objective pupil after the detection SLM, ``(B, N, N)``.

        The arguments are those of :meth:`intensity` (a mirror or a point guide star; an
        incoherent bead has no return field). Its camera fields are
        :meth:`~ForwardModel.camera_fields`; a pupil phase ``phi`` of the return light (what a
        refinement fits) multiplies it, ``field * exp(i phi)``.
        """
        if sample.reflector == "bead":
            raise ValueError("an incoherent bead has no return pupil field; use intensity")
        geometry, active, exc, det = self._light(sample, exc_slm_rad, det_slm_rad, exc_rad,
                                                 det_rad, layer_rad, mirror_z_um)
        self._active = active
        try:
            return self._return_pupil(self._exc_pupil(exc, geometry), det, geometry)
        finally:
            self._active = None

    def excitation_intensity(
        self,
        sample: Sample,
        *,
        exc_slm_rad: Any = None,
        exc_rad: Any = None,
        layer_rad: Any = None,
    ) -> Any:
        """Excitation intensity at the reflector plane, ``(B, 2N, 2N)``, differentiable.

        What a two-photon detector's scan sees (a bead's image is its square,
        :mod:`napari_reflao.optics.scanning`): the excitation SLM half (``exc_slm_rad``,
        radians, ``(J,)`` or ``(B, J)``) through its registration and the off-conjugate
        propagation, the excitation beam's static aberration, the pupil-plane sample phase
        ``exc_rad`` and the layer ``layer_rad`` (radians), on the full-period focal grid (pitch
        ``lambda / 4 NA``, ``2N`` samples), relative to the unaberrated peak. Equal to
        ``|ForwardModel.excitation_field|^2`` of the same inputs.
        """
        geometry, active, exc, _ = self._light(sample, exc_slm_rad, None, exc_rad, None,
                                               layer_rad, None)
        self._active = active
        try:
            e = self._focus_from_pupil(self._exc_pupil(exc, geometry), geometry, None)
        finally:
            self._active = None
        return e.real**2 + e.imag**2

    @property
    def pupil_basis(self) -> Any:
        """Zernike modes ``Z_1 .. Z_J`` on the pupil grid, ``(J, N, N)`` (piston 0, 0 outside)."""
        return self._zern.reshape(self.n_modes, self._n, self._n)

    def _light(
        self, sample: Sample, exc_slm_rad: Any, det_slm_rad: Any, exc_rad: Any, det_rad: Any,
        layer_rad: Any, mirror_z_um: Sequence[float] | None,
    ) -> tuple[Sample, dict[str, Any], Any, Any]:
        """The geometry, the phases the hooks return, and both SLM fields of one evaluation."""
        n, xp = self._n, self.xp
        has_layer = layer_rad is not None or sample.layer_rad is not None
        finite = has_layer and sample.layer_distance_um is not None
        geometry = dataclasses.replace(
            sample, exc_rad=None, det_rad=None,
            layer_rad=np.zeros(1) if has_layer else None,
            layer_distance_um=sample.layer_distance_um if has_layer else None,
        )
        zs = [sample.mirror_z_um] if mirror_z_um is None else [float(z) for z in mirror_z_um]
        if not zs or not all(np.isfinite(zs)):
            raise ValueError(f"mirror_z_um must be finite micrometres, got {mirror_z_um!r}")
        p = self.params
        rho = pupil_polar(n)[0]
        zphase = np.stack([mirror_defocus_phase(rho, z, p.wavelength_um, p.na, p.n_immersion)
                           * self._mask for z in zs])
        pe = pd = xp.real(zphase)  # (Z, N, N)

        def given(arg: Any, own: Any, name: str) -> Any:
            value = arg if arg is not None else own
            return None if value is None else self._modes(value, name)

        e = given(exc_rad, sample.exc_rad, "exc_rad")
        d = given(det_rad, sample.det_rad, "det_rad")
        lay = given(layer_rad, sample.layer_rad, "layer_rad")
        if e is not None:
            pe = pe + self._phase(e, self._zern, n)
        if d is not None:
            pd = pd + self._phase(d, self._zern, n)
        active: dict[str, Any] = {}
        if lay is not None:
            lay_n = self._phase(lay, self._zern, n)
            if finite:
                active["layer_ext"] = self._phase(lay, self._zern_ext, 2 * n)
                active["layer_pupil"] = lay_n
            else:
                pe, pd = pe + lay_n, pd + lay_n
        active["phases"] = (pe, pd)
        exc_slm = self._modes(exc_slm_rad if exc_slm_rad is not None else np.zeros(1), "exc_slm")
        det_slm = self._modes(det_slm_rad if det_slm_rad is not None else np.zeros(1), "det_slm")
        return geometry, active, self.slm_field(exc_slm, "exc"), self.slm_field(det_slm, "det")

    def counts(self, intensity: Any, scale: Any, pedestal: Any) -> Any:
        """Mean camera counts ``scale * I + pedestal`` (before noise and 8-bit rounding).

        Parameters
        ----------
        intensity
            ``(B, P, M, M)`` normalised intensities (:meth:`intensity`).
        scale, pedestal
            Counts per unit normalised intensity and the dark offset (counts), each a number or
            a ``(B,)`` tensor (one exposure per stack).
        """
        torch = self.xp.torch
        s = torch.as_tensor(scale, dtype=intensity.dtype, device=intensity.device)
        b = torch.as_tensor(pedestal, dtype=intensity.dtype, device=intensity.device)
        if s.ndim == 1:
            s = s[:, None, None, None]
        if b.ndim == 1:
            b = b[:, None, None, None]
        return intensity * s + b

    # ------------------------------------------------------------------ hooks into ForwardModel
    def _pupil_phases(self, sample: Sample) -> tuple[Any, Any]:
        if self._active is None:
            return super()._pupil_phases(sample)
        return self._active["phases"]  # type: ignore[no-any-return]

    def _layer_phase_ext(self, coeffs: np.ndarray) -> Any:
        if self._active is None:
            return super()._layer_phase_ext(coeffs)
        return self._active["layer_ext"]

    def _layer_pupil_phase(self, sample: Sample) -> Any:
        if self._active is None:
            return super()._layer_pupil_phase(sample)
        return self._active["layer_pupil"]
