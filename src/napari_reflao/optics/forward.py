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
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from napari_reflao.optics._backend import make_backend
from napari_reflao.optics.parameters import CameraModel, Imperfections, OpticalParams, Sample
from napari_reflao.optics.pupil import (
    focal_coordinates,
    mirror_defocus_phase,
    pupil_coordinates,
    pupil_polar,
)
from napari_reflao.optics.zernike import phase_map, zernike

__all__ = [
    "ForwardModel",
    "InsufficientMemoryError",
    "PhaseStepError",
    "available_memory_bytes",
    "max_phase_step",
]

Array = Any


class InsufficientMemoryError(MemoryError, ValueError):
    """A forward model whose grids would not fit in the memory this machine has free.

    A :class:`MemoryError` (it is one, only raised before allocating) and a :class:`ValueError`
    (bad input for this machine: ``except ValueError`` of a caller that reports bad input
    catches it too). Raised by :class:`ForwardModel` before anything is allocated.
    """


def available_memory_bytes() -> int | None:
    """Memory this process could still allocate, bytes; ``None`` where it cannot be told.

    Linux: ``MemAvailable`` of ``/proc/meminfo`` (free memory plus the reclaimable caches),
    bounded by a cgroup v2 limit (``/sys/fs/cgroup/memory.max`` minus ``memory.current``, a
    container's); elsewhere the free physical pages (``os.sysconf``).
    """
    import os

    avail: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, OSError, ValueError):
            return None
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            used = int(f.read().strip())
        if limit != "max":
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return avail


def _estimate_memory_bytes(
    params: OpticalParams,
    imperfections: Imperfections,
    n_modes: int,
    batch: int = 1,
    copy_bytes: int = 0,
) -> int:
    """Peak memory (bytes) of a forward model: its constants, then ``batch`` stacks at once.

    Fitted to tracemalloc peaks (N = 256, 512; within ~10 %): building the model holds each
    SLM basis (``J`` float64 maps, the excitation one on the beam grid ``(beam_fill N)^2`` when
    off-conjugate) plus one transient copy and a few pupil maps; rendering holds about
    ``8 + 17 B`` complex128 pupil-sized arrays (fields, FFT buffers, layer propagation) and the
    camera outputs. ``copy_bytes`` per pixel and mode: backend copies of the bases (torch,
    single precision).
    """
    n2 = float(params.pupil_size_px) ** 2
    j = int(n_modes)
    exc_area = n2
    if imperfections.exc_slm_offset_mm != 0.0:
        exc_area = (min(2.0, imperfections.beam_fill) * params.pupil_size_px) ** 2
    bases = 8 * (j * (n2 + exc_area) + j * n2 + 4 * n2) + copy_bytes * j * (n2 + exc_area)
    p, m = params.n_planes, params.camera_size_px
    cameras = 3 * 16 * params.pupil_size_px * p * m + batch * 3 * p * m * m * 8
    working = 16 * n2 * (8 + 17 * batch)
    return int(bases + cameras + working)


def _format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n:.0f} B"
        n /= 1024
    raise AssertionError  # pragma: no cover


class PhaseStepError(ValueError):
    """The pupil phase changes by more than pi between neighbouring pupil pixels."""


def max_phase_step(phase_rad: np.ndarray, mask: np.ndarray) -> float:
    """Largest phase difference (radians) between neighbouring pixels that are both in ``mask``."""
    dx = np.abs(np.diff(phase_rad, axis=-1))[..., mask[:, 1:] & mask[:, :-1]]
    dy = np.abs(np.diff(phase_rad, axis=-2))[..., mask[1:, :] & mask[:-1, :]]
    return float(max(dx.max(initial=0.0), dy.max(initial=0.0)))


def _dft(out_coords: np.ndarray, in_coords: np.ndarray, sign: int, step: float) -> np.ndarray:
    """1-D DFT matrix ``step * exp(sign 2 pi i out_k in_i)`` of shape (len(out), len(in))."""
    return step * np.exp(sign * 2j * np.pi * np.outer(out_coords, in_coords))


def _apply(a: Array, left: Array, right_t: Array) -> Array:
    """Separable transform ``left @ a @ right_t`` over the last two axes."""
    return left @ (a @ right_t)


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


class ForwardModel:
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
        p = self.params
        n = p.pupil_size_px
        self._n = n
        self._drho = 2.0 / n
        self._r = focal_coordinates(n, self._drho)  # pupil coordinates, pupil radii
        self._r2 = focal_coordinates(2 * n, self._drho)  # extended pupil grid, +/-2
        self._u2 = focal_coordinates(2 * n, 0.25)  # full-period focal grid
        self._ucam = focal_coordinates(p.camera_size_px, p.camera_pitch)
        self._mask = pupil_polar(n)[0] <= 1.0
        # excitation-SLM grid when it is off-conjugate: the extended grid cropped to the beam
        self._rs = self._r2[np.abs(self._r2) <= self.imperfections.beam_fill + 1e-9]
        self._plan = self._make_plan()
        xp = self.xp
        self._disk = xp.real(self._plan.disk)
        self._basis_exc = xp.real(self._plan.basis_exc)
        self._basis_det = xp.real(self._plan.basis_det)
        self._cam_t = xp.complex(self._plan.cam_t)
        self._cam_lt = xp.complex(np.ascontiguousarray(self._plan.cam_l.transpose(0, 2, 1)))
        self._cache: OrderedDict[Any, Any] = OrderedDict()
        #: FFT threads per camera transform; ``None``: 2 for a batch, 1 for a single stack
        self.fft_workers: int | None = None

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
        need = self.memory_bytes(1)
        avail = available_memory_bytes()
        if avail is None or need <= avail:
            return
        n = self.params.pupil_size_px
        fit = 0
        lo, hi = 8, n // 2  # half-sizes: pupil_size_px is even
        while lo <= hi:
            mid = (lo + hi) // 2
            try:
                trial = self.params.with_(pupil_size_px=2 * mid)
            except ValueError:  # a camera field the smaller grid cannot hold
                lo = mid + 1
                continue
            size = _estimate_memory_bytes(
                trial, self.imperfections, self.n_modes, 1, self._copy_bytes()
            )
            if size <= avail:
                fit, lo = 2 * mid, mid + 1
            else:
                hi = mid - 1
        advice = (
            f"use pupil_size_px (--pupil-size) <= {fit}"
            if fit
            else "free some memory or use a smaller camera_size_px (--camera-size)"
        )
        raise InsufficientMemoryError(
            f"pupil grid {n} px needs ~{_format_bytes(need)} ({self.n_modes} modes), this "
            f"machine has {_format_bytes(avail)} free: {advice}"
        )

    # ------------------------------------------------------------------ constants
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
        p, imp, n = self.params, self.imperfections, self._n
        disk = self._mask.astype(float)
        if imp.exc_slm_offset_mm != 0.0:
            basis_exc = self._slm_basis(imp.exc_registration, self._rs)
        else:
            basis_exc = self._slm_basis(imp.exc_registration, self._r) * disk.ravel()
        basis_det = self._slm_basis(imp.det_registration, self._r) * disk.ravel()
        # Z4 = sqrt(3) (2 x^2 + 2 y^2 - 1) is separable: fold each camera plane's defocus into
        # its DFT matrices (exp(i d sqrt3 (2 r^2 - 1/2)) per axis).
        d = _dft(self._ucam, self._r, -1, self._drho)
        lefts, rights = [], []
        for delta in p.defocus_planes_rad:
            f = np.exp(1j * delta * math.sqrt(3.0) * (2.0 * self._r**2 - 0.5))
            dk = d * f[None, :]
            lefts.append(dk)
            rights.append(dk.T)
        e0 = float(disk.sum() * self._drho**2)
        # each side carries 1/sqrt(e0): camera fields come out normalised to the unaberrated focus
        cam_t = np.concatenate(rights, axis=1) / math.sqrt(e0)
        cam_l = np.stack(lefts) / math.sqrt(e0)
        steps = np.array([max_phase_step(b.reshape(n, n), self._mask) for b in basis_det])
        if basis_exc.shape[1] == n * n:
            steps_exc = np.array([max_phase_step(b.reshape(n, n), self._mask) for b in basis_exc])
        else:
            s = self._rs.size
            m2 = np.hypot(*np.meshgrid(self._rs, self._rs)) <= imp.beam_fill
            steps_exc = np.array([max_phase_step(b.reshape(s, s), m2) for b in basis_exc])
        return _Plan(disk, basis_exc, basis_det, cam_t, cam_l, e0**2, e0, steps_exc, steps)

    def _const(self, key: Any, make: Any) -> Any:
        """Memoised constant; least recently used entries beyond 32 are dropped."""
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        value = self._cache[key] = make()
        while len(self._cache) > 32:
            self._cache.popitem(last=False)
        return value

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
            xp = self.xp
            return xp.complex(prop), xp.complex(prop.T.copy()), xp.real(beam)

        return self._const("exc_prop", make)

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
        self, phi: Array, size: int, what: str, coeffs: Array | None = None, steps: Any = None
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
        steps = self._plan.step_exc if half == "exc" else self._plan.step_det
        self._check_step(
            phi, size, f"{'excitation' if half == 'exc' else 'detection'} SLM phase", c, steps
        )
        return phi.reshape(c.shape[0], size, size)

    def slm_field(self, coefficients: Any, half: str = "exc") -> Array:
        """Complex reflectance ``exp(i phi)`` of an SLM half on its grid (see :meth:`slm_phase`)."""
        return self.xp.exp_i(self.slm_phase(coefficients, half))

    @property
    def exc_slm_coords(self) -> np.ndarray:
        """1-D coordinates (objective pupil radii) of the grid the excitation SLM field lives on."""
        return (self._rs if self.imperfections.exc_slm_offset_mm != 0.0 else self._r).copy()

    @property
    def pupil_coords(self) -> np.ndarray:
        """1-D coordinates (pupil radii) of the ``N x N`` objective pupil grid."""
        return self._r.copy()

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
        if self.imperfections.exc_slm_offset_mm != 0.0:
            prop, prop_t, beam = self._exc_propagator()
            pupil = _apply(slm_field * beam, prop, prop_t) * self._disk
        else:
            pupil = slm_field * self._disk
        pe, _ = self._pupil_phases(sample)
        return pupil * xp.exp_i(pe)

    def _to_layer(self, pupil: Array, sample: Sample) -> Array:
        """Excitation field at the layer (extended pupil coordinates) after crossing it."""
        assert sample.layer_distance_um is not None and sample.layer_rad is not None
        to_layer, _, _ = self._layer_ops(sample.layer_distance_um)
        p2 = _apply(pupil, to_layer, to_layer.T)
        return p2 * self.xp.exp_i(self._layer_phase_ext(sample.layer_rad))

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
                ret = _apply(q2, from_layer, from_layer.T)[None] * amp[:, None, None]
            else:
                x, y = pupil_coordinates(n)
                wave = xp.complex(np.exp(-2j * np.pi * (x * x0 + y * y0)))
                ret = wave[None] * amp[:, None, None]
        return ret * self._disk * xp.exp_i(pd) * det_field

    def _pinhole(self, pupil: Array) -> Array:
        d = self.params.pinhole_diameter
        if d is None:
            return pupil
        xp = self.xp

        def make() -> tuple[Array, Array, Array, Array]:
            g = _dft(self._u2, self._r, -1, self._drho)
            h = _dft(self._r, self._u2, +1, 0.25)
            uu = np.hypot(*np.meshgrid(self._u2, self._u2))
            circ = (uu <= d / 2.0).astype(float)
            return xp.complex(g), xp.complex(g.T.copy()), xp.complex(h), xp.real(circ)

        g, gt, h, circ = self._const("pinhole", make)
        focal = _apply(pupil, g, gt) * circ
        return _apply(focal, h, h.T) * self._disk  # relay optics after the pinhole: same NA

    def camera_fields(self, pupil: Array) -> Array:
        """Complex camera fields ``(B, P, M, M)`` from a return pupil field.

        Normalised to the unaberrated in-focus field.
        """
        pupil = self._pinhole(pupil)
        return self.xp.stack(list(self._camera_planes(pupil)), axis=1)

    def _fft_factors(self) -> tuple[int, list[np.ndarray], np.ndarray] | None:
        """Pre/post factors of the pruned-FFT camera transform, or None when it does not apply.

        With ``u_k r_i = (k - b)(i - a) / N_fft`` (``N_fft = N / (2 pitch)``, ``a = (N-1)/2``,
        ``b = (M-1)/2``) the pixel-centred DFT is an ordinary FFT between a pre-multiplication
        (which also carries each plane's defocus and the normalisation) and a unit-modulus
        post-multiplication; only the first ``M`` outputs of each 1-D FFT are kept.
        """

        def make() -> tuple[int, list[np.ndarray], np.ndarray] | None:
            p, n = self.params, self._n
            nf = n / (2.0 * p.camera_pitch)
            m = p.camera_size_px
            if self.xp.name != "numpy" or abs(nf - round(nf)) > 1e-9 or round(nf) < max(n, m):
                return None
            nf_i = round(nf)
            a, b = (n - 1) / 2.0, (m - 1) / 2.0
            i = np.arange(n)
            base = np.exp(2j * np.pi * b * i / nf_i) * self._drho / math.sqrt(self._plan.e0)
            pres = []
            for delta in p.defocus_planes_rad:
                f = base * np.exp(1j * delta * math.sqrt(3.0) * (2.0 * self._r**2 - 0.5))
                pres.append(f.astype(self.xp.cdtype))  # separable: the same factor per axis
            k = np.arange(m)
            post1 = np.exp(2j * np.pi * k * a / nf_i) * np.exp(-2j * np.pi * a * b / nf_i)
            return nf_i, pres, np.outer(post1, post1).astype(self.xp.cdtype)

        return self._const("fft_factors", make)

    def _camera_planes(self, pupil: Array, phase_exact: bool = True) -> Any:
        """Yield the normalised camera field of each plane, ``(B, M, M)``.

        ``phase_exact=False`` lets the FFT path skip the unit-modulus output phase (intensity).
        """
        xp = self.xp
        fft = self._fft_factors()
        if fft is not None:
            import scipy.fft

            nf, pres, post = fft
            m, n = self.params.camera_size_px, self._n
            b = pupil.shape[0]
            workers = self.fft_workers or (2 if b > 1 else 1)  # one stack: threads cost more
            # zero-padded work buffers, reused: only their leading blocks are ever written
            buf_x = self._const(("fft_buf_x", b), lambda: np.zeros((b, n, nf), xp.cdtype))
            buf_y = self._const(("fft_buf_y", b), lambda: np.zeros((b, nf, m), xp.cdtype))
            for pre in pres:
                # x factor on the way in, y factor fused with the copy into the second buffer
                np.multiply(pupil, pre, out=buf_x[..., :n])
                x = scipy.fft.fft(buf_x, axis=-1, workers=workers)
                np.multiply(x[..., :m], pre[:, None], out=buf_y[:, :n, :])
                y = scipy.fft.fft(buf_y, axis=-2, workers=workers)[..., :m, :]
                yield y * post if phase_exact else y
            return
        m = self.params.camera_size_px
        b, n = pupil.shape[0], self._n
        # Two large GEMMs per plane instead of B small ones: with P^T, X = P^T [D_k^T ...] holds
        # (D_k P)^T side by side; transposing each block back gives (D_k P), then (D_k P) D_k^T.
        x = (xp.swap_last(pupil).reshape(b * n, n) @ self._cam_t).reshape(b, n, -1)
        for k in range(self.params.n_planes):
            xk = xp.swap_last(x[..., k * m : (k + 1) * m]).reshape(b * m, n)
            yield (xk @ self._cam_lt[k]).reshape(b, m, m)

    def _camera_intensity(self, pupil: Array) -> Array:
        """Normalised camera intensities ``(B, P, M, M)`` from a return pupil field."""
        pupil = self._pinhole(pupil)
        planes = self._camera_planes(pupil, phase_exact=False)
        xp = self.xp
        if xp.name != "numpy":
            return xp.stack([xp.abs2(e) for e in planes], axis=1)
        m = self.params.camera_size_px
        out = np.empty((pupil.shape[0], self.params.n_planes, m, m), dtype=xp.rdtype)
        for k, e in enumerate(planes):  # |E|^2 straight into the output, no temporaries
            o = out[:, k]
            np.abs(e, out=o)  # twice as fast as re^2 + im^2 on the strided views
            np.square(o, out=o)
        return out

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
            assert sample.layer_rad is not None
            pd = pd + xp.real(self._sample_phase(sample.layer_rad))
        return self._camera_intensity(self._disk * xp.exp_i(pd) * det_field)

    def intensity_stack(self, exc_rad: Any, det_rad: Any, sample: Sample | None = None) -> Array:
        """Noise-free camera intensities ``(B, P, M, M)`` (or ``(P, M, M)`` for 1-D inputs).

        Normalised so the unaberrated in-focus reflected peak is 1.
        """
        _, batched_e = self._coeffs(exc_rad, "exc_rad")
        _, batched_d = self._coeffs(det_rad, "det_rad")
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

    # ------------------------------------------------------------------ cameras
    def render(self, intensity: Array, camera: CameraModel | None = None, rng: Any = None) -> Array:
        """8-bit camera images from normalised intensities (``(..., P, M, M)``).

        Auto-exposure scales each stack (all planes together) so its brightest pixel reaches
        ``camera.auto_level_counts``; a fixed exposure multiplies by ``camera.exposure``.
        """
        camera = camera if camera is not None else CameraModel()
        xp = self.xp
        if camera.exposure is None:
            peak = xp.amax(intensity, axis=(-3, -2, -1))
            scale = camera.auto_level_counts / (peak + 1e-30)
            scale = scale[..., None, None, None]
        else:
            scale = camera.exposure
        return xp.quantise(intensity, scale, camera, xp.rng(rng))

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

    def to_numpy(self, a: Array) -> np.ndarray:
        """Backend array -> numpy array."""
        return self.xp.to_numpy(a)

    @property
    def pupil_mask(self) -> np.ndarray:
        """Boolean unit-disk aperture on the ``N x N`` pupil grid."""
        return self._mask.copy()

    @property
    def full_focal_coords(self) -> np.ndarray:
        """1-D coordinates (``lambda/NA``) of the full-period focal grid."""
        return self._u2.copy()

    @property
    def camera_coords(self) -> np.ndarray:
        """1-D coordinates (``lambda/NA``) of the camera grid at the sample-conjugate plane."""
        return self._ucam.copy()

    def describe(self) -> dict[str, Any]:
        """Plain-data summary of the model (for metadata and reports)."""
        from dataclasses import asdict

        return {
            "params": asdict(self.params),
            "imperfections": asdict(self.imperfections),
            "n_modes": self.n_modes,
            "backend": self.xp.name,
            "precision": self.xp.precision,
        }
