"""Refinement: fit the differentiable forward model to the focus stacks already taken.

A network's estimate is right only inside its training distribution, and it extracts less than
a stack holds (docs/sensing.md: the Cramér–Rao bound is 0.002–0.009 rad a mode, the networks
0.03–0.05). Starting from the network's guess, a maximum-likelihood fit of the model to the
camera counts recovers what the stack can see:

- the **return phase** ``r`` in the detection pupil: the phase the returning light carries
  beyond what the SLM halves display. For a point guide star it is the sample's aberration of
  the return pass; on a mirror (pupil-plane sample, both passes) it is
  ``(-1)^m s_exc + s_det``, so the even modes of a twice-crossed sample arrive doubled and the
  odd ones cancel -- the stack sees the combined return phase, not the split.
- per stack, the exposure scale (counts per unit intensity: auto-exposure differs stack to
  stack) and a dark pedestal (read noise clipped at zero lifts the dark level), solved with the
  phase: without the pedestal the fit runs off in defocus to mimic it.

The model of what the SLM displays (both halves with their registrations, the off-conjugate
excitation SLM, the reflector at each stack's axial offset) is fixed; only the return phase is
free. The fit is Levenberg–Marquardt on the weighted residuals (camera noise: photon noise of
``photons_per_count`` electrons a count, read noise, 8-bit rounding; saturated pixels left out),
its Jacobian by forward differentiation of the camera field
(``dI/dr_j = 2 Re(conj(E) F{i Z_j P})``), with the nuisance parameters in the same step. Its
Fisher information gives each mode's standard deviation; modes whose sigma is large are the ones
the stack cannot see, left to the network (or a two-photon search) by the caller.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, RigProfile, Sample

if TYPE_CHECKING:
    from collections.abc import Sequence

    from napari_reflao.optics.differentiable import DifferentiableModel

__all__ = ["Refinement", "Refiner", "refiner_for"]


@dataclass
class Refinement:
    """The outcome of one fit (radians, Noll ``Z_1 .. Z_J``, detection-pupil coordinates).

    Attributes
    ----------
    return_rad
        Fitted return phase ``r`` (``(J,)``; modes not fitted keep their start value).
    start_rad
        Where the fit started (the network's estimate of ``r``).
    sigma_rad
        Per-mode standard deviation from the Fisher information at the optimum (``(J,)``; the
        nuisance parameters marginalised; ``inf`` for modes not fitted; piston 0), scaled up by
        ``sqrt(reduced_chi2)`` where the model fits worse than the noise.
    fitted_modes
        Noll indices fitted.
    iterations
        Jacobian evaluations (Levenberg–Marquardt steps tried, accepted or not, are
        ``evaluations``).
    evaluations
        Forward evaluations of the model.
    reduced_chi2
        Weighted residual per degree of freedom at the end (1: the noise; above: model misfit).
    start_reduced_chi2
        The same at the start.
    stopped_by
        ``"converged"`` (the cost fell by less than ``tolerance``), ``"iterations"`` or
        ``"stalled"`` (no step lowered the cost).
    scale, pedestal
        Per stack: counts per unit normalised intensity, dark offset (counts).
    elapsed_s
        Wall time of the fit (seconds).
    starts
        Fits tried: 1, or 2–4 when the first ended far above the noise (``restart_chi2``) and
        the fit started again (low orders first, where there are higher ones; from a flat
        guess; from a coordinate scan of the start) and kept the best.
    """

    return_rad: np.ndarray
    start_rad: np.ndarray
    sigma_rad: np.ndarray
    fitted_modes: tuple[int, ...]
    iterations: int
    evaluations: int
    reduced_chi2: float
    start_reduced_chi2: float
    stopped_by: str
    scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pedestal: np.ndarray = field(default_factory=lambda: np.zeros(0))
    elapsed_s: float = 0.0
    starts: int = 1

    def seen_modes(self, max_sigma_rad: float = 0.05) -> tuple[int, ...]:
        """Fitted modes whose sigma is at most ``max_sigma_rad`` (radians): what the stack saw."""
        return tuple(j for j in self.fitted_modes if self.sigma_rad[j - 1] <= max_sigma_rad)


class Refiner:
    """Fits the return phase of focus stacks with a :class:`DifferentiableModel`.

    Parameters
    ----------
    params
        The rig's optics and camera sampling (must match the stacks: planes, size, pitch).
    imperfections
        The rig's registrations and off-conjugate excitation SLM (default
        :meth:`Imperfections.typical`, what the simulator and the shipped networks assume).
    n_modes
        ``J``, modes per path.
    camera
        The camera's noise (``photons_per_count``, ``read_noise_counts``); exposure and
        background are fitted per stack whatever it says.
    modes
        Noll indices to fit (default ``Z2 .. ZJ``).
    max_iterations
        Most Levenberg–Marquardt Jacobians a fit evaluates. Far from the optimum the residuals
        are large and Gauss–Newton steps, all accepted, shorten: a 2 rad sample on a mirror
        (4 rad of return phase in one high mode) took 33–81 steps to reach the noise.
    tolerance
        Converged when an accepted step lowers the cost by less than this fraction.
    restart_chi2
        A fit that ends with a reduced chi-square above this did not find the optimum's basin
        (the noise gives 1): it is tried again from three other starts -- the low orders
        (``Z2..Z11``) first with the rest held, then all; from a flat guess; and from a
        coordinate scan of the start (:attr:`scan_span_rad`) -- and the best is kept (``None``:
        never).
    scan_span_rad
        The scan's reach: each fitted mode from Z4 on is tried alone at the start's value
        ``+/- scan_span_rad`` (radians of return phase, steps of 0.5 rad) and the best single
        move kept, twice, before the fit. It finds one mode far off (an aberration concentrated
        in one high-order mode, beyond the network's training) that the fit's local steps do
        not reach; ``0``: no scan.
    window_px
        Side of the central camera window fitted (pixels, at most the camera's; default 96 or
        the camera's size if smaller). Most of the light of a focus aberrated by up to ~2.5 rad
        RMS lies within the central 96 x 96 of the default 192 (24 lambda/NA); outside is
        mostly dark noise. A 2 rad guide star is fitted as well on 96 as on 128 pixels (1.2 mrad
        RMS a mode either way) in 0.9 s instead of 1.6 s: the fit's cost grows with the window.
    device
        torch device for the model.
    """

    def __init__(
        self,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        n_modes: int = 28,
        *,
        camera: CameraModel | None = None,
        modes: Sequence[int] | None = None,
        max_iterations: int = 100,
        tolerance: float = 1e-4,
        restart_chi2: float | None = 2.0,
        scan_span_rad: float = 5.0,
        window_px: int | None = None,
        device: Any = None,
    ) -> None:
        from dataclasses import replace

        from napari_reflao.optics.differentiable import DifferentiableModel

        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
        if not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"tolerance must be a number > 0, got {tolerance!r}")
        params = params if params is not None else OpticalParams()
        self.camera_px = params.camera_size_px
        if window_px is None:
            window = min(96, self.camera_px)
            window -= (self.camera_px - window) % 2
        else:
            window = int(window_px)
        if not 8 <= window <= self.camera_px or (self.camera_px - window) % 2:
            raise ValueError(
                f"window_px must be 8..{self.camera_px} pixels and differ from the camera's "
                f"{self.camera_px} by an even number (a centred crop), got {window_px!r}")
        self.window_px = window
        self.model: DifferentiableModel = DifferentiableModel(
            replace(params, camera_size_px=window), imperfections, n_modes, device=device)
        self.n_modes = self.model.n_modes
        self.camera = camera if camera is not None else CameraModel()
        fitted = tuple(range(2, self.n_modes + 1)) if modes is None else tuple(
            int(j) for j in modes)
        bad = [j for j in fitted if not 2 <= j <= self.n_modes]
        if bad or not fitted:
            raise ValueError(
                f"modes must be Noll indices 2..{self.n_modes} (piston is invisible), got "
                f"{list(fitted)}")
        self.modes = fitted
        self.max_iterations = max_iterations
        self.tolerance = float(tolerance)
        if restart_chi2 is not None and not (math.isfinite(restart_chi2) and restart_chi2 > 1):
            raise ValueError(f"restart_chi2 must be a number > 1 (the noise gives 1) or None, "
                             f"got {restart_chi2!r}")
        self.restart_chi2 = None if restart_chi2 is None else float(restart_chi2)
        if not (math.isfinite(scan_span_rad) and 0 <= scan_span_rad <= 2 * math.pi):
            raise ValueError(f"scan_span_rad must be in [0, 2 pi] radians, got {scan_span_rad!r}")
        self.scan_span_rad = float(scan_span_rad)

    # ------------------------------------------------------------------ the known light
    def base_field(
        self,
        reflector: str,
        exc_slm_rad: Any,
        det_slm_rad: Any,
        z_offsets_um: Sequence[float],
    ) -> Any:
        """Return pupil field ``(K, N, N)`` of what the SLM shows, before the sample's phase.

        ``reflector``: ``"mirror"`` or ``"point"`` (guide star on the axis); one field per axial
        offset of the reflector (micrometres).
        """
        if reflector not in ("mirror", "point"):
            raise ValueError(f"reflector must be 'mirror' or 'point', got {reflector!r}")
        m = self.model
        with m.torch.no_grad():
            return m.return_field(Sample(reflector=reflector),  # type: ignore[arg-type]
                                  exc_slm_rad=exc_slm_rad, det_slm_rad=det_slm_rad,
                                  mirror_z_um=[float(z) for z in z_offsets_um])

    def _planes(self, pupil: Any) -> Any:
        """Camera fields ``(B, P, M, M)`` of return pupils ``(B, N, N)`` (linear in the field)."""
        return self.model.camera_fields(pupil)

    # ------------------------------------------------------------------ the fit
    def refine(
        self,
        stacks: np.ndarray,
        start_rad: Any,
        *,
        reflector: str,
        exc_slm_rad: Any = None,
        det_slm_rad: Any = None,
        z_offsets_um: Sequence[float] | None = None,
    ) -> Refinement:
        """Maximum-likelihood return phase of ``stacks``, started from ``start_rad``.

        Parameters
        ----------
        stacks
            ``(K, P, M, M)`` (or ``(P, M, M)``) uint8 camera counts, one stack per offset.
        start_rad
            The start of the return phase (radians, ``(J,)``), e.g. from the network.
        reflector
            ``"mirror"`` or ``"point"``.
        exc_slm_rad, det_slm_rad
            What the SLM halves displayed for these stacks (radians; ``None`` flat).
        z_offsets_um
            The reflector's axial offset of each stack (micrometres; default 0 for each).

        Returns
        -------
        Refinement
        """
        t0 = time.perf_counter()
        s = np.asarray(stacks)
        if s.ndim == 3:
            s = s[None]
        m = self.model
        p = m.params
        shape = (p.n_planes, self.camera_px, self.camera_px)
        if s.ndim != 4 or tuple(s.shape[1:]) != shape:
            raise ValueError(f"stacks must have shape (K, {shape[0]}, {shape[1]}, {shape[2]}) "
                             f"to match the refinement's optics, got {s.shape}")
        o = (self.camera_px - self.window_px) // 2
        s = s[..., o:o + self.window_px, o:o + self.window_px]
        k = s.shape[0]
        zs = [0.0] * k if z_offsets_um is None else [float(z) for z in z_offsets_um]
        if len(zs) != k:
            raise ValueError(f"{k} stacks but {len(zs)} z offsets")
        start = np.zeros(self.n_modes)
        st = np.asarray(start_rad, dtype=float).ravel()[: self.n_modes]
        if not np.all(np.isfinite(st)):
            raise ValueError("start_rad contains NaN or inf")
        start[: st.size] = st
        start[0] = 0.0
        torch = m.torch
        base = self.base_field(reflector, exc_slm_rad, det_slm_rad, zs)
        fit = _Fit(self, base, s)
        with torch.no_grad():
            out = fit.run(start, self.modes)
            if self.restart_chi2 is not None and out.reduced_chi2 > self.restart_chi2:
                # the start lay outside the basin of the optimum (chi2 far above the noise):
                # the low orders first with the rest held, then all; and from a flat guess
                tries = []
                low = tuple(j for j in self.modes if j <= 11)
                if low and low != self.modes:
                    first = fit.run(start, low)
                    tries.append(fit.run(first.return_rad, self.modes))
                    tries[-1].evaluations += first.evaluations
                tries.append(fit.run(np.zeros(self.n_modes), self.modes))
                scanned = tuple(j for j in self.modes if j >= 4)
                if self.scan_span_rad > 0 and scanned:
                    moved, cost_evaluations = fit.scan(start, scanned, self.scan_span_rad)
                    tries.append(fit.run(moved, self.modes))
                    tries[-1].evaluations += cost_evaluations
                best = min([out, *tries], key=lambda f: f.reduced_chi2)
                best.starts = 1 + len(tries)
                best.evaluations = out.evaluations + sum(f.evaluations for f in tries)
                best.start_rad = start.copy()
                best.start_reduced_chi2 = out.start_reduced_chi2
                out = best
        out.elapsed_s = time.perf_counter() - t0
        return out


class _Fit:
    """One Levenberg–Marquardt fit of ``(r, scale_k, pedestal_k)`` to ``K`` stacks."""

    def __init__(self, refiner: Refiner, base: Any, stacks: np.ndarray):
        m = refiner.model
        self.r, self.m, self.torch = refiner, m, m.torch
        torch = self.torch
        dt = torch.float64
        self.data = torch.as_tensor(stacks, device=base.device).to(dt)
        self.valid = (self.data < 255).to(dt)  # saturated pixels say only "at least 255"
        self.base = base
        self.zern = m.pupil_basis  # (J, N, N)
        self.k = stacks.shape[0]
        cam = refiner.camera
        self.ppc, self.read2 = float(cam.photons_per_count), float(cam.read_noise_counts) ** 2

    def _field(self, coeffs: np.ndarray) -> Any:
        torch = self.torch
        c = torch.as_tensor(coeffs, dtype=self.zern.dtype, device=self.base.device)
        phi = torch.tensordot(c, self.zern, dims=1)  # (N, N)
        return self.base * torch.polar(torch.ones_like(phi), phi)  # (K, N, N)

    def _intensity(self, coeffs: np.ndarray, jacobian: bool) -> tuple[Any, Any]:
        torch = self.torch
        pupil = self._field(coeffs)
        e = self.r._planes(pupil)  # (K, P, M, M)
        i = (e.real**2 + e.imag**2).to(torch.float64)
        if not jacobian:
            return i, None
        f = len(self.idx)
        dp = (1j * self.zfit)[:, None] * pupil[None]  # (F, K, N, N)
        de = self.r._planes(dp.reshape(f * self.k, *pupil.shape[1:]))
        de = de.reshape(f, self.k, *e.shape[1:])
        di = 2.0 * (e.real[None] * de.real + e.imag[None] * de.imag)  # Re(conj(E) dE)
        return i, di

    def _mean(self, i: Any, a: Any, b: Any) -> Any:
        """Mean counts ``(..., K, P, M, M)`` of intensities ``i`` at scale ``a``, pedestal ``b``.

        ``a`` and ``b`` are ``(..., K)`` (counts per unit intensity, counts); any leading
        batch axes broadcast.
        """
        return i * a[..., None, None, None] + b[..., None, None, None]

    def _weights(self, mu: Any, pedestal: Any) -> Any:
        """Inverse variances (counts^-2) of the counts about mean ``mu`` (``(..., K, P, M, M)``).

        Photon noise of the signal above ``pedestal`` (``(..., K)`` counts), read noise and the
        8-bit rounding; saturated pixels weigh 0. Leading batch axes broadcast.
        """
        signal = (mu - pedestal[..., None, None, None]).clamp(min=0.0)
        return self.valid / (signal / self.ppc + self.read2 + 1.0 / 12.0)

    def _nuisance(self, i: Any, w: Any) -> tuple[Any, Any]:
        """Weighted linear least squares of scale and pedestal per stack (``(..., K)`` each).

        ``i`` the model's intensities and ``w`` the weights, ``(..., K, P, M, M)``; leading
        batch axes broadcast (one solve per trial and stack).
        """
        dims = (-3, -2, -1)
        y = self.data
        s_ww, s_wx, s_wy = w.sum(dims), (w * i).sum(dims), (w * y).sum(dims)
        s_wxx, s_wxy = (w * i * i).sum(dims), (w * i * y).sum(dims)
        det = s_ww * s_wxx - s_wx**2
        a = (s_ww * s_wxy - s_wx * s_wy) / det
        b = (s_wxx * s_wy - s_wx * s_wxy) / det
        return a, b

    def _start_weights(self) -> Any:
        """Weights from the data themselves (a pedestal of 2 counts): before any model."""
        torch = self.torch
        return self._weights(self.data, torch.full((self.k,), 2.0, dtype=torch.float64,
                                                   device=self.data.device))

    def _costs(self, pupils: Any) -> Any:
        """The fit's cost of each of ``V`` return pupils ``(V, K, N, N)``, as at a start.

        Per trial the nuisance (scale, pedestal per stack) is solved by weighted least squares
        twice: with the data's weights, then with the model's (as :meth:`run` starts).
        """
        torch = self.torch
        v = pupils.shape[0]
        e = self.r._planes(pupils.reshape(v * self.k, *pupils.shape[2:]))
        i = (e.real**2 + e.imag**2).to(torch.float64).reshape(v, self.k, *e.shape[1:])
        w = self._start_weights()
        for _ in range(2):
            a, b = self._nuisance(i, w)
            mu = self._mean(i, a, b)
            w = self._weights(mu, b)
        return ((self.data - mu) ** 2 * w).sum((-4, -3, -2, -1))

    def scan(self, start: np.ndarray, modes: tuple[int, ...], span_rad: float,
             step_rad: float = 0.5, rounds: int = 2) -> tuple[np.ndarray, int]:
        """``start`` with the best single-mode moves of a coordinate scan; the evaluations made.

        Each round tries every mode of ``modes`` alone at its current value ``+/- k step_rad``
        up to ``span_rad`` (radians; the first round from ``start``) and keeps the one move
        that lowers the cost most (none if none does: the scan ends).
        """
        torch = self.torch
        c = np.asarray(start, dtype=float).copy()
        offsets = np.arange(step_rad, span_rad + 1e-9, step_rad)
        offsets = np.concatenate([-offsets[::-1], offsets])
        off = torch.as_tensor(offsets, dtype=self.zern.dtype, device=self.base.device)
        evaluations = 0
        for _ in range(rounds):
            pupil = self._field(c)  # (K, N, N)
            best = float(self._costs(pupil[None])[0])
            move = None
            evaluations += 1
            for j in modes:
                turn = torch.polar(torch.ones_like(off[:, None, None]),
                                   off[:, None, None] * self.zern[j - 1][None])  # (V, N, N)
                costs = self._costs(pupil[None] * turn[:, None])
                evaluations += len(offsets)
                k = int(torch.argmin(costs))
                if float(costs[k]) < best:
                    best, move = float(costs[k]), (j, c[j - 1] + offsets[k])
            if move is None:
                break
            c[move[0] - 1] = move[1]
        return c, evaluations

    def _cost(self, i: Any, a: Any, b: Any, w: Any) -> float:
        """Weighted squared residual (the negative log-likelihood up to constants)."""
        return float(((self.data - self._mean(i, a, b)) ** 2 * w).sum())

    def run(self, start: np.ndarray, modes: tuple[int, ...]) -> Refinement:
        """Fit ``modes`` (Noll) from ``start`` (``(J,)`` radians; the others held there)."""
        self.start = np.asarray(start, dtype=float).copy()
        self.modes = tuple(modes)
        self.idx = [j - 1 for j in self.modes]
        self.zfit = self.zern[self.idx]  # (F, N, N)
        torch = self.torch
        r = self.r
        coeffs = self.start.copy()
        i, _ = self._intensity(coeffs, False)
        a, b = self._nuisance(i, self._start_weights())
        w = self._weights(self._mean(i, a, b), b)
        dof = max(float(self.valid.sum()) - len(self.idx) - 2 * self.k, 1.0)
        cost = self._cost(i, a, b, w)
        start_chi2 = cost / dof
        lam, evaluations, iterations = 1e-3, 1, 0
        stopped_by = "iterations"
        h = None
        f = len(self.idx)
        for _ in range(r.max_iterations):
            i, di = self._intensity(coeffs, True)
            iterations += 1
            evaluations += 1
            jac, resid = self._system(i, di, a, b)
            h, g = self._normal(jac, w, resid)
            accepted = False
            for _try in range(8):
                damp = h + lam * torch.diag(torch.diagonal(h).clamp(min=1e-12))
                try:
                    step = torch.linalg.solve(damp, g)
                except RuntimeError:  # singular: damp harder
                    lam *= 10.0
                    continue
                trial = coeffs.copy()
                trial[self.idx] += step[:f].cpu().numpy()
                a_t, b_t = a + step[f:f + self.k], b + step[f + self.k:]
                i_t, _ = self._intensity(trial, False)
                evaluations += 1
                c_t = self._cost(i_t, a_t, b_t, w)
                if c_t < cost:
                    accepted = True
                    break
                lam *= 4.0
            if not accepted:
                stopped_by = "stalled"
                break
            lam = max(lam / 3.0, 1e-7)
            coeffs, a, b, i = trial, a_t, b_t, i_t
            # re-weight with the new model (IRLS) and re-solve the linear nuisance exactly
            w = self._weights(self._mean(i, a, b), b)
            a, b = self._nuisance(i, w)
            new_cost = self._cost(i, a, b, w)
            drop = (cost - new_cost) / max(cost, 1e-30)
            cost = new_cost
            if abs(drop) < r.tolerance:
                stopped_by = "converged"
                break
        # Fisher information at the end point (the last Jacobian, refreshed if the fit moved)
        i, di = self._intensity(coeffs, True)
        evaluations += 1
        jac, resid = self._system(i, di, a, b)
        h, _ = self._normal(jac, w, resid)
        chi2 = cost / dof
        sigma = np.full(r.n_modes, np.inf)
        sigma[0] = 0.0
        try:
            cov = torch.linalg.inv(h)
            var = torch.diagonal(cov)[:f].clamp(min=0.0).cpu().numpy()
            sigma[self.idx] = np.sqrt(var) * math.sqrt(max(chi2, 1.0))
        except RuntimeError:
            pass
        return Refinement(
            return_rad=coeffs, start_rad=self.start.copy(), sigma_rad=sigma,
            fitted_modes=self.modes, iterations=iterations, evaluations=evaluations,
            reduced_chi2=chi2, start_reduced_chi2=start_chi2, stopped_by=stopped_by,
            scale=a.cpu().numpy(), pedestal=b.cpu().numpy())

    def _normal(self, jac: Any, w: Any, resid: Any) -> tuple[Any, Any]:
        """Normal matrix ``J^T W J`` and gradient ``J^T W r`` (float64) of a Jacobian."""
        torch = self.torch
        wv = w.reshape(-1)
        jw = jac * wv.to(jac.dtype)[None, :]
        h = (jw @ jac.T).to(torch.float64)
        g = (jw.to(torch.float64) @ resid)
        return h, g

    def _system(self, i: Any, di: Any, a: Any, b: Any) -> tuple[Any, Any]:
        """Jacobian ``(F + 2K, pixels)`` of the mean counts and the residual ``(pixels,)``."""
        torch = self.torch
        f, k = len(self.idx), self.k
        resid = (self.data - self._mean(i, a, b)).reshape(-1)
        dt = di.dtype
        cols = [(di * a.to(dt)[None, :, None, None, None]).reshape(f, -1)]
        eye = torch.eye(k, dtype=dt, device=i.device)[:, :, None, None, None]
        cols.append((eye * i.to(dt)[None]).reshape(k, -1))  # d mu / d scale_k
        cols.append((eye * torch.ones_like(i, dtype=dt)[None]).reshape(k, -1))  # d / d pedestal
        return torch.cat(cols, dim=0), resid


def refiner_for(optical_params: Any, n_modes: int, *, pupil_size_px: int = 128,
                rig: RigProfile | None = None, **kwargs: Any) -> Refiner:
    """A :class:`Refiner` with the instrument a model was trained for (its ``optical_params``).

    The optics, imperfections and camera noise recorded in the model (what the network assumes
    of the rig); the pupil grid is ``pupil_size_px`` (128 samples aberrations up to ~2.5 rad RMS
    and keeps a fit fast). With ``rig`` (a calibrated :class:`~napari_reflao.optics.RigProfile`)
    the fit models *that* rig instead: its registrations, SLM distance, beam, static
    aberrations, camera planes and noise; the camera crop and pitch stay the model's (the
    stacks are the network's input). ``kwargs`` go to :class:`Refiner`.
    """
    from dataclasses import replace

    from napari_reflao.optics.parameters import optics_from_plain

    built = optics_from_plain(optical_params)
    params = replace(built.get("params", OpticalParams()), pupil_size_px=int(pupil_size_px))
    if rig is None:
        return Refiner(params, built.get("imperfections"), n_modes, camera=built.get("camera"),
                       **kwargs)
    if rig.params.n_planes != params.n_planes:
        raise ValueError(f"the rig profile has {rig.params.n_planes} camera planes but the "
                         f"model {params.n_planes}: is it this rig's profile?")
    rig_params = replace(rig.params, pupil_size_px=params.pupil_size_px,
                         camera_size_px=params.camera_size_px, camera_pitch=params.camera_pitch)
    return Refiner(rig_params, rig.imperfections, n_modes, camera=rig.camera, **kwargs)
