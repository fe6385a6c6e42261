"""Calibrating the rig: fit a :class:`~napari_reflao.optics.RigProfile` to stacks of known patterns.

On a mirror at the focus, a designed set of SLM patterns is displayed (each Zernike mode of
low order at +/- a known amplitude on each half, one stack each) and the forward model of the
rig is fitted to the camera counts: both halves' registrations, the excitation SLM's distance
from the conjugate plane, the beam's apodisation, each camera plane's defocus and lateral
offset, the static aberration of each path (Z5..Z15) and the mirror's axial position (a
nuisance), with every stack's exposure and dark pedestal solved alongside.

The fit is a maximum a posteriori Levenberg–Marquardt on the camera noise model of the
refinement (photon noise, read noise, 8-bit rounding; saturated pixels out), with a Gaussian
prior of each parameter around the starting profile whose width is the parameter's documented
spread over real rigs (:func:`~napari_reflao.optics.parameter_names`). The prior keeps the
fit well posed where the stacks say nothing; its posterior standard deviation says which
parameters the stacks did pin down. A parameter whose posterior sigma is more than half its
prior's is reported *unidentified* (the prior keeps it near its starting value).

Patterns held out of the fit check it: their reduced chi-square under the fitted profile must
be near the noise floor (1) and below the starting profile's, or no profile is written.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics import (
    CameraModel,
    ForwardModel,
    RigProfile,
    Sample,
    parameter_names,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = [
    "RigCalibration",
    "RigCalibrationError",
    "calibrate_rig",
    "calibration_patterns",
    "fit_rig_profile",
    "heldout_patterns",
]

#: Modes displayed one at a time on each half, and their amplitude (radians).
PATTERN_MODES = (4, 5, 6, 7, 8, 9, 10, 11)
PATTERN_RAD = 0.8


class RigCalibrationError(ValueError):
    """The stacks cannot calibrate the rig (misfit, too few patterns, wrong shapes)."""


def calibration_patterns(n_modes: int = 28, *, amplitude_rad: float = PATTERN_RAD,
                         modes: Sequence[int] = PATTERN_MODES) -> tuple[np.ndarray, np.ndarray]:
    """The designed patterns of a rig calibration: ``(exc (K, J), det (K, J))`` radians.

    A flat SLM; then each of ``modes`` at ``+amplitude_rad`` and ``-amplitude_rad`` on the
    excitation half alone and on the detection half alone; then defocus and astigmatism on both
    halves at once (a registration mismatch shows there). ``K = 1 + 4 len(modes) + 4``
    (37 for the default eight modes).
    """
    j = int(n_modes)
    bad = [m for m in modes if not 2 <= m <= j]
    if bad:
        raise ValueError(f"pattern modes must be Noll indices 2..{j}, got {bad}")
    rows: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(j), np.zeros(j))]
    for half in ("exc", "det"):
        for m in modes:
            for sign in (1.0, -1.0):
                c = np.zeros(j)
                c[m - 1] = sign * amplitude_rad
                rows.append((c, np.zeros(j)) if half == "exc" else (np.zeros(j), c))
    for m, sign in ((4, 1.0), (4, -1.0), (5, 1.0), (6, -1.0)):
        if m <= j:
            c = np.zeros(j)
            c[m - 1] = sign * amplitude_rad
            rows.append((c, c.copy()))
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def heldout_patterns(n_modes: int = 28, n: int = 6, *, seed: int = 20261223,
                     rms_rad: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Random patterns that check a calibration and are never fitted: ``(exc, det)`` radians.

    Each half a random combination of Z4..Z11 of ``rms_rad`` RMS (seeded).
    """
    gen = np.random.default_rng(seed)
    j = int(n_modes)
    out = []
    for _ in range(2):
        c = np.zeros((n, j))
        c[:, 3:min(11, j)] = gen.standard_normal((n, min(11, j) - 3))
        c *= rms_rad / np.linalg.norm(c, axis=1, keepdims=True).clip(1e-12)
        out.append(c)
    return out[0], out[1]


@dataclass
class RigCalibration:
    """What a rig calibration measured (units: each parameter's own, see ``units``).

    Attributes
    ----------
    profile
        The fitted profile (``sigma``, ``unidentified`` and ``fit`` filled in).
    start
        The profile the fit started from.
    names, units
        The fitted parameters' names and units.
    values, start_values
        Fitted and starting values.
    sigma, prior_sigma
        Posterior and prior standard deviations.
    identified
        Per parameter: the stacks pinned it down (posterior sigma below half the prior's).
    reduced_chi2
        Weighted residual per degree of freedom of the fitted patterns (1: the noise).
    heldout_reduced_chi2, start_heldout_reduced_chi2
        The same on the held-out patterns, for the fitted and the starting profile (on the
        profile's own pupil grid where the grid's bias was taken out, the fit's otherwise).
    iterations, evaluations
        Levenberg–Marquardt steps and forward evaluations (a Jacobian is one per parameter).
    frames
        Camera stacks the calibration took (fitted + held out; 0 when given stacks).
    rig_time_s
        What those frames cost on the rig (seconds; the microscope's timing).
    elapsed_s
        CPU wall time of the fit (seconds).
    improved
        The fitted profile explains the held-out patterns better than the start.
    report
        Lines of text on what was measured and what could not be.
    two_photon_frames
        Two-photon frames of the excitation measurement (0 when not measured).
    excitation
        The excitation measurement (:class:`~napari_reflao.correction.ExcitationCalibration`)
        or ``None``.
    grid_bias
        Per parameter, what the fit grid's model error had added and was taken out of
        ``values`` (``fit_rig_profile(debias=True)``; zeros where nothing was: the grids the
        same, or a parameter not identified).
    """

    profile: RigProfile
    start: RigProfile
    names: list[str]
    units: list[str]
    values: np.ndarray
    start_values: np.ndarray
    sigma: np.ndarray
    prior_sigma: np.ndarray
    identified: np.ndarray
    reduced_chi2: float
    heldout_reduced_chi2: float
    start_heldout_reduced_chi2: float
    iterations: int
    evaluations: int
    frames: int = 0
    rig_time_s: float = 0.0
    elapsed_s: float = 0.0
    improved: bool = False
    report: list[str] = field(default_factory=list)
    two_photon_frames: int = 0
    excitation: Any = None
    grid_bias: np.ndarray | None = None

    def grid_bias_text(self) -> str | None:
        """One line on the fit grid's bias taken out of the values, or None where none was."""
        if self.grid_bias is None or not np.any(self.grid_bias):
            return None
        moved = np.abs(self.grid_bias) / np.where(self.sigma > 0, self.sigma, np.inf)
        worst = int(np.argmax(moved))
        fit = self.profile.fit
        return (f"taken out of {int(np.count_nonzero(self.grid_bias))} parameters: the fit's "
                f"{fit.get('fit_grid_px')} px pupil against the profile's "
                f"{fit.get('heldout_grid_px')} px had moved them by up to {moved[worst]:.1f} "
                f"sigma ({self.names[worst]})")

    def table(self) -> list[dict[str, Any]]:
        """One row per parameter: its name, unit, start, value, sigma and prior sigma.

        Also whether it was identified, and the grid bias taken out of its value (0 where
        none was).
        """
        bias = np.zeros(len(self.names)) if self.grid_bias is None else self.grid_bias
        return [
            {"name": n, "unit": u, "start": float(s), "value": float(v), "sigma": float(sg),
             "prior_sigma": float(ps), "identified": bool(i), "grid_bias": float(g)}
            for n, u, s, v, sg, ps, i, g in zip(self.names, self.units, self.start_values,
                                                self.values, self.sigma, self.prior_sigma,
                                                self.identified, bias, strict=True)
        ]


class _Model:
    """The rig's stacks as a function of the parameter vector (finite-difference Jacobian)."""

    def __init__(self, start: RigProfile, names: list[str], exc: np.ndarray, det: np.ndarray,
                 pupil_size_px: int, window_px: int, n_modes: int):
        self.start, self.names = start, names
        self.exc, self.det = exc, det
        self.pupil, self.window, self.n_modes = pupil_size_px, window_px, n_modes
        self.evaluations = 0

    def profile(self, theta: np.ndarray) -> RigProfile:
        return self.start.with_values(dict(zip(self.names, theta.tolist(), strict=True)))

    def intensity(self, theta: np.ndarray, exc: np.ndarray | None = None,
                  det: np.ndarray | None = None) -> np.ndarray:
        prof = self.profile(theta)
        params = prof.params.with_(pupil_size_px=self.pupil, camera_size_px=self.window)
        model = ForwardModel(params, prof.imperfections, self.n_modes, check_sampling=False)
        self.evaluations += 1
        sample = Sample()  # the mirror defines the focus: the camera planes are relative to it
        out = model.intensity_stack(self.exc if exc is None else exc,
                                    self.det if det is None else det, sample)
        return np.asarray(out, dtype=float)


class _Noise:
    """Camera noise weights, and per-stack exposure and pedestal by weighted least squares."""

    def __init__(self, data: np.ndarray, camera: CameraModel):
        self.data = data.astype(float)
        self.valid = (data < 255).astype(float)
        self.ppc = float(camera.photons_per_count)
        self.read2 = float(camera.read_noise_counts) ** 2

    def weights(self, mu: np.ndarray, pedestal: np.ndarray) -> np.ndarray:
        signal = np.clip(mu - pedestal[:, None, None, None], 0.0, None)
        return self.valid / (signal / self.ppc + self.read2 + 1.0 / 12.0)

    def nuisance(self, i: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = i.shape[0]
        x, y, ww = i.reshape(k, -1), self.data.reshape(k, -1), w.reshape(k, -1)
        s_ww, s_wx, s_wy = ww.sum(1), (ww * x).sum(1), (ww * y).sum(1)
        s_wxx, s_wxy = (ww * x * x).sum(1), (ww * x * y).sum(1)
        det = s_ww * s_wxx - s_wx**2
        return (s_ww * s_wxy - s_wx * s_wy) / det, (s_wxx * s_wy - s_wx * s_wxy) / det

    def project(self, jac: np.ndarray, i: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``jac`` with each stack's exposure and pedestal directions taken out, in place.

        ``jac`` is ``(Q, K * P * M * M)`` (d counts / d parameter), ``i`` the model intensities
        ``(K, P, M, M)``, ``w`` the weights. The exposure ``a_k`` and pedestal ``b_k`` are
        re-solved for every parameter vector, so a change of the parameters that only
        brightens a stack (``d counts`` along ``i_k`` or along 1) costs nothing: the normal
        equations of the parameters alone need the Jacobian projected, stack by stack,
        orthogonally (in the ``w`` metric) to ``span{i_k, 1}`` (variable projection, Golub &
        Pereyra 1973, in Kaufman's form). Unprojected, they overstate the curvature of every
        brightness-like parameter (the beam's apodisation, the halves' scales, the planes'
        defocus): too small sigmas, and Levenberg–Marquardt steps too short to reach the
        optimum along them.
        """
        k = i.shape[0]
        x, ww = i.reshape(k, -1), w.reshape(k, -1)
        jr = jac.reshape(jac.shape[0], k, -1)
        s_ww, s_wx, s_wxx = ww.sum(1), (ww * x).sum(1), (ww * x * x).sum(1)
        t1 = np.einsum("kn,qkn->qk", ww, jr)
        t2 = np.einsum("kn,qkn->qk", ww * x, jr)
        det = s_wxx * s_ww - s_wx**2
        c_x = (s_ww * t2 - s_wx * t1) / det
        c_1 = (s_wxx * t1 - s_wx * t2) / det
        jr -= c_x[..., None] * x[None]
        jr -= c_1[..., None]
        return jac

    def solve(self, i: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Exposure, pedestal, weights and the chi-square of intensities ``i`` (IRLS, 2 rounds)."""
        k = i.shape[0]
        w = self.weights(self.data, np.full(k, 2.0))
        for _ in range(2):
            a, b = self.nuisance(i, w)
            mu = i * a[:, None, None, None] + b[:, None, None, None]
            w = self.weights(mu, b)
        a, b = self.nuisance(i, w)
        mu = i * a[:, None, None, None] + b[:, None, None, None]
        return a, b, w, float(((self.data - mu) ** 2 * w).sum())


def static_modes_of(names: list[str]) -> tuple[int, ...]:
    """The Noll indices of the static-aberration parameters among ``names``."""
    return tuple(int(n.split("[Z")[1].rstrip("]")) for n in names if "static_rad[Z" in n)


def _centroid(img: np.ndarray) -> np.ndarray:
    """Intensity centroid ``(x, y)`` of an image above its median (pixels)."""
    w = np.clip(img - np.median(img), 0.0, None)
    y, x = np.indices(img.shape)
    total = w.sum()
    return np.array([(w * x).sum() / total, (w * y).sum() / total]) if total > 0 else np.zeros(2)


def _centred(theta: np.ndarray, names: list[str], model: _Model, noise: _Noise) -> np.ndarray:
    """The start with each fitted camera shift moved to where its plane's light is.

    A camera shifted by ``s`` pixels sees the focus ``s`` pixels the other way: the centroid of
    every stack's plane, data against the starting model, gives ``s`` to a fraction of a
    pixel -- far closer than a Levenberg-Marquardt start several pixels off would reach.
    """
    inten = model.intensity(theta)
    for k in range(noise.data.shape[1]):
        d = np.mean([_centroid(noise.data[i, k]) - _centroid(inten[i, k])
                     for i in range(noise.data.shape[0])], axis=0)
        for axis, delta in zip("xy", d, strict=True):
            name = f"camera_shift_px[{k}].{axis}"
            if name in names:
                theta[names.index(name)] -= float(delta)
    return theta


def _crop(stacks: np.ndarray, window: int) -> np.ndarray:
    m = stacks.shape[-1]
    o = (m - window) // 2
    return stacks[..., o:o + window, o:o + window]


def fit_rig_profile(
    stacks: np.ndarray,
    exc_rad: np.ndarray,
    det_rad: np.ndarray,
    start: RigProfile | None = None,
    *,
    heldout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    n_modes: int = 15,
    pupil_size_px: int = 64,
    window_px: int = 64,
    max_iterations: int = 30,
    tolerance_chi2: float = 0.1,
    max_reduced_chi2: float = 3.0,
    fit: Sequence[str] | None = None,
    progress: Callable[[int, float], None] | None = None,
    debias: bool = True,
) -> RigCalibration:
    """Fit a rig profile to focus stacks of a mirror at focus under known SLM patterns.

    Parameters
    ----------
    stacks
        ``(K, P, M, M)`` uint8 camera counts, one stack per pattern.
    exc_rad, det_rad
        ``(K, J)`` what each SLM half displayed (radians; e.g. :func:`calibration_patterns`).
    start
        Where the fit starts and the centre of its prior (default the typical rig with the
        stacks' camera planes).
    heldout
        ``(stacks, exc_rad, det_rad)`` of patterns not fitted, to check the fit on; default
        none (then ``improved`` compares the fitted patterns).
    n_modes
        Zernike modes of the model (``Z1 .. Z_J``; the patterns' extra modes are dropped).
    pupil_size_px, window_px
        The fit's pupil grid and the central camera window fitted (pixels). A mirror under
        the calibration patterns keeps its light inside the central 64 pixels of a 0.25
        ``lambda/NA`` camera.
    max_iterations
        Levenberg–Marquardt steps at most.
    tolerance_chi2
        Converged when a step lowers the cost by less than this, in chi-square units (one unit
        is one sigma of a parameter).
    max_reduced_chi2
        A fit that ends above this does not explain the stacks: :class:`RigCalibrationError`.
    fit
        Names of the parameters to fit (default all of ``parameter_names(start,
        static="return")``); the others are held at ``start``.
    progress
        ``progress(iteration, reduced_chi2)`` after each step.
    debias
        Take out the fit grid's bias (default): the fit models the rig on ``pupil_size_px``,
        coarser than the grid the profile is used on (``start.params.pupil_size_px``, the
        simulator's and the refinement's), and that model error moves the brightness-like
        parameters (the halves' scales, the outer planes' defocus) by 1-2 sigma. The fitted
        profile's own patterns are rendered noise-free on its grid (with the fit's exposures,
        pedestals and saturated pixels) and fitted again from it; the offset is the bias of
        the fit at this rig (a parametric bootstrap), subtracted from every identified
        parameter (``grid_bias`` of the result). Skipped where the two grids are the same.
        The held-out check then judges the written profile on its own grid.

    Returns
    -------
    RigCalibration

    Raises
    ------
    RigCalibrationError
        Shapes that do not match, fewer patterns than parameters' worth of data, or a fit
        that does not explain the stacks (is it a mirror at focus? the right config?).
    """
    t0 = time.perf_counter()
    s = np.asarray(stacks)
    exc = np.atleast_2d(np.asarray(exc_rad, dtype=float))[:, :n_modes]
    det = np.atleast_2d(np.asarray(det_rad, dtype=float))[:, :n_modes]
    if s.ndim != 4 or s.shape[0] != exc.shape[0] or exc.shape != det.shape:
        raise RigCalibrationError(
            f"stacks (K, P, M, M) and patterns (K, J) must match: stacks {s.shape}, exc "
            f"{exc.shape}, det {det.shape}")
    if start is None:
        start = RigProfile.typical()
    if s.shape[1] != start.params.n_planes:
        raise RigCalibrationError(f"the stacks have {s.shape[1]} planes but the profile "
                                  f"{start.params.n_planes}")
    m = s.shape[-1]
    if window_px > m or (m - window_px) % 2:
        raise RigCalibrationError(f"window_px {window_px} must be at most the camera's {m} "
                                  "pixels and differ from it by an even number")
    params = parameter_names(start, static="return")
    if fit is not None:
        wanted = list(fit)
        known = {q.name for q in params}
        unknown = [n for n in wanted if n not in known]
        if unknown or not wanted:
            raise RigCalibrationError(
                f"fit must name parameters of napari_reflao.optics.parameter_names(static="
                f"'return'), got {unknown or wanted!r}")
        params = [q for q in params if q.name in wanted]
    names = [p.name for p in params]
    prior = np.array([p.spread for p in params])
    steps = np.array([p.step for p in params])
    theta0 = start.values(names)
    model = _Model(start, names, exc, det, pupil_size_px, window_px, n_modes)
    noise = _Noise(_crop(s, window_px), start.camera)
    k = s.shape[0]
    dof = max(float(noise.valid.sum()) - 2 * k, 1.0)
    apod = names.index("beam_apodisation") if "beam_apodisation" in names else None

    def lower(theta: np.ndarray) -> np.ndarray:
        t = theta.copy()
        if apod is not None:
            t[apod] = max(t[apod], 0.0)  # a beam is never more than flat
        return t

    def evaluate(theta: np.ndarray) -> tuple[np.ndarray, float, tuple[Any, ...]]:
        inten = model.intensity(theta)
        a, b, w, chi = noise.solve(inten)
        prior_cost = float((((theta - theta0) / prior) ** 2).sum())
        return inten, chi + prior_cost, (a, b, w, chi)

    def jacobian(theta: np.ndarray, inten: np.ndarray, a: np.ndarray,
                 free: np.ndarray) -> np.ndarray:
        jac = np.zeros((theta.size, inten.size))
        for p in np.flatnonzero(free):
            t = theta.copy()
            t[p] += steps[p]
            jac[p] = ((model.intensity(lower(t)) - inten) / steps[p]
                      * a[:, None, None, None]).ravel()
        return jac

    # Stages: the cameras and the registrations first (they move the light the most), then
    # everything; a fit started far from the rig otherwise trades the SLM's distance and the
    # static aberrations for each other in a valley that does not hold on new patterns.
    geometric = np.array([n.split("[")[0].split(".")[0] in (
        "exc_registration", "det_registration", "defocus_planes_rad", "camera_shift_px")
        for n in names])
    stages = [(geometric, max(2, max_iterations // 3))] if 0 < geometric.sum() < len(names) else []
    stages.append((np.ones(len(names), bool), max_iterations))
    theta = _centred(theta0.copy(), names, model, noise)
    inten, cost, (a, b, w, chi) = evaluate(theta)
    iterations = 0
    for free, n_steps in stages:
        lam = 1.0
        for _ in range(n_steps):
            iterations += 1
            mu = inten * a[:, None, None, None] + b[:, None, None, None]
            resid = (noise.data - mu).ravel()
            jac = noise.project(jacobian(theta, inten, a, free)[free], inten, w)
            wv = w.ravel()
            # exposure and pedestal are re-solved exactly at every trial: the normal
            # equations are those of the free parameters alone, on the Jacobian projected
            # off the nuisance directions (_Noise.project)
            pr = prior[free]
            h = (jac * wv) @ jac.T + np.diag(1.0 / pr**2)
            g = (jac * wv) @ resid - (theta[free] - theta0[free]) / pr**2
            accepted = False
            for _try in range(6):
                step = np.zeros_like(theta)
                step[free] = np.linalg.solve(h + lam * np.diag(np.diag(h)), g)
                trial = lower(theta + step)
                try:
                    i_t, c_t, extra = evaluate(trial)
                except ValueError:  # a step out of the model's range (a shift > 0.5 radii)
                    lam *= 10.0
                    continue
                if c_t < cost:
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                break
            drop = (cost - c_t) / max(cost, 1e-30)
            theta, inten, cost, (a, b, w, chi) = trial, i_t, c_t, extra
            lam = max(lam / 10.0, 1e-6)
            if progress is not None:
                progress(iterations, chi / dof)
            # converged when a step gains less than a tenth of a chi-square unit: one unit is
            # one sigma of a parameter, and a valley (the beam against the halves' scales)
            # is crawled along in steps far larger than the relative drop says
            if drop * cost < tolerance_chi2:
                break
    # posterior covariance at the optimum (the last Jacobian is close enough for sigmas)
    jac = noise.project(jacobian(theta, inten, a, np.ones(len(names), bool)), inten, w)
    wv = w.ravel()
    h = (jac * wv) @ jac.T + np.diag(1.0 / prior**2)
    chi2 = chi / dof
    h_inv = np.linalg.inv(h)
    cov = h_inv * max(chi2, 1.0)
    # The excitation's own static aberration is held at the start (a mirror barely sees it):
    # its prior spread still moves what was fitted. Its share of each parameter's uncertainty
    # is added (the "consider" covariance: H^-1 H_fc P_c H_cf H^-1).
    consider = parameter_names(start, static_modes_of(names)) if static_modes_of(names) else []
    c_params = [q for q in consider if q.name.startswith("exc_static_rad")]
    if c_params:
        fitted_here = model.profile(theta)
        jc = np.empty((len(c_params), inten.size))
        for q, par in enumerate(c_params):
            # more of the excitation's own static mode at the same return phase: the camera
            # arm's changes by -(-1)^m as much
            jn = int(par.name.split("[Z")[1].rstrip("]"))
            moved = fitted_here.with_values({
                par.name: fitted_here.value(par.name) + par.step,
                f"return_static_rad[Z{jn}]": fitted_here.value(f"return_static_rad[Z{jn}]")})
            c_model = _Model(moved, [], exc, det, pupil_size_px, window_px, n_modes)
            jc[q] = ((c_model.intensity(np.zeros(0)) - inten) / par.step
                     * a[:, None, None, None]).ravel()
            model.evaluations += 1
        gain = h_inv @ ((jac * wv) @ jc.T)  # d(fitted) / d(held)
        cov = cov + gain @ np.diag([q.spread**2 for q in c_params]) @ gain.T
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    identified = sigma < 0.5 * prior
    values = theta  # the prior holds what the stacks do not see near its start
    if chi2 > max_reduced_chi2:
        raise RigCalibrationError(
            f"the rig model does not explain the calibration stacks (reduced chi-square "
            f"{chi2:.2f}, limit {max_reduced_chi2:g}; the noise gives 1): is a clean mirror at "
            "the focus, are the cameras the config's, is the SLM showing the patterns? No "
            "profile was written")
    fine_px = int(start.params.pupil_size_px)
    grid_bias = np.zeros(len(names))
    judge = model  # the model the held-out patterns are predicted with
    boot_evaluations = 0
    if debias and fine_px != int(pupil_size_px):
        judge = _Model(start, names, exc, det, fine_px, window_px, n_modes)
        grid_bias, boot_evaluations = _grid_bias(
            values, names, judge, noise, a, b, n_modes=n_modes, pupil_size_px=pupil_size_px,
            window_px=window_px, max_iterations=max_iterations, tolerance_chi2=tolerance_chi2)
        grid_bias = np.where(identified, grid_bias, 0.0)  # the prior holds the others
        values = lower(values - grid_bias)
    fitted = model.profile(values)
    if heldout is not None:
        hs, he, hd = heldout
        he = np.atleast_2d(np.asarray(he, dtype=float))[:, :n_modes]
        hd = np.atleast_2d(np.asarray(hd, dtype=float))[:, :n_modes]
        hn = _Noise(_crop(np.asarray(hs), window_px), start.camera)
        hdof = max(float(hn.valid.sum()) - 2 * hn.data.shape[0], 1.0)
        h_fit = hn.solve(judge.intensity(values, he, hd))[3] / hdof
        h_start = hn.solve(judge.intensity(theta0, he, hd))[3] / hdof
    else:
        h_fit = chi2
        h_start = noise.solve(model.intensity(theta0))[3] / dof
    units = [p.unit for p in params]
    sig = {n: float(sg) for n, sg, ok in zip(names, sigma, identified, strict=True) if ok}
    unident = tuple(n for n, ok in zip(names, identified, strict=True) if not ok)
    elapsed = time.perf_counter() - t0
    fit_info = {"reduced_chi2": chi2, "heldout_reduced_chi2": h_fit,
                "start_heldout_reduced_chi2": h_start, "patterns": int(k),
                "fit_grid_px": int(pupil_size_px), "heldout_grid_px": judge.pupil,
                "grid_bias": {n: float(g) for n, g in zip(names, grid_bias, strict=True) if g},
                "heldout_patterns": 0 if heldout is None else int(np.asarray(heldout[0]).shape[0]),
                "elapsed_s": elapsed,
                "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    profile = replace(fitted, sigma=sig, unidentified=unident, fit=fit_info,
                      name=start.name if start.name and start.name != "typical" else "calibrated")
    return RigCalibration(
        profile=profile, start=start, names=names, units=units,
        values=values, start_values=theta0, sigma=sigma, prior_sigma=prior,
        identified=identified, reduced_chi2=chi2, heldout_reduced_chi2=h_fit,
        start_heldout_reduced_chi2=h_start,
        iterations=iterations, elapsed_s=elapsed, evaluations=model.evaluations + (
            judge.evaluations if judge is not model else 0) + boot_evaluations,
        improved=h_fit < h_start, grid_bias=grid_bias)


def _grid_bias(values: np.ndarray, names: list[str], fine: _Model, noise: _Noise,
               a: np.ndarray, b: np.ndarray, **fit_kwargs: Any) -> tuple[np.ndarray, int]:
    """The coarse fit's bias at ``values``: noise-free stacks on ``fine``'s grid, fitted again.

    The stacks are the expected counts ``a I + b`` of the fitted exposures ``a`` and pedestals
    ``b`` (so the noise weights are the data's), saturated where the data were; the refit
    starts at ``values`` with its prior centred there (the prior then pulls nowhere) and
    fits the same parameters. Returns the refit minus ``values`` (each parameter's unit) and
    the forward evaluations it took.
    """
    expected = fine.intensity(values) * a[:, None, None, None] + b[:, None, None, None]
    counts = np.where(noise.valid > 0, np.minimum(expected, 254.99), 255.0)
    here = fine.profile(values)
    boot = fit_rig_profile(counts, fine.exc, fine.det, here, n_modes=fit_kwargs.pop("n_modes"),
                           fit=names, max_reduced_chi2=np.inf, debias=False, **fit_kwargs)
    return boot.values - values, boot.evaluations + 1


def calibrate_rig(
    microscope: Any,
    start: RigProfile | None = None,
    *,
    n_heldout: int = 6,
    modes: Sequence[int] = PATTERN_MODES,
    progress: Callable[[str], None] | None = None,
    excitation: bool | None = None,
    **fit_kwargs: Any,
) -> RigCalibration:
    """Calibrate the rig on a mirror: display the designed patterns, take a stack each, fit.

    Then, with a two-photon detector and beads on the mirror, measure the excitation's own
    static aberration (:func:`~napari_reflao.correction.calibrate_excitation`), which no
    stack can see, into the profile.

    Parameters
    ----------
    microscope
        A :class:`napari_reflao.acquisition.Microscope` with a clean mirror at the focus
        (``display``, ``snap_stack``, ``counts``, ``rig_time_s``, ``n_modes``).
    start
        The profile to start from (default typical with the microscope's optics). Its SLM
        halves are given the microscope's layout (:meth:`RigProfile.with_slm_windows`): the
        profile written ends each half where its pixels do.
    n_heldout
        Random patterns displayed too but kept out of the fit, to check it.
    modes
        The modes of the designed patterns (:func:`calibration_patterns`).
    progress
        Called with one line of text per pattern and per fit step.
    excitation
        Measure the excitation's static aberration after the fit: ``None`` (default) when the
        microscope has a two-photon detector (a dark first frame -- no beads -- is reported in
        ``report`` and the profile keeps its excitation part), ``True`` always (a dark frame
        raises), ``False`` never.
    fit_kwargs
        Passed to :func:`fit_rig_profile`.

    Returns
    -------
    RigCalibration
        ``frames`` and ``rig_time_s`` count every stack taken, ``two_photon_frames`` and
        ``rig_time_s`` the excitation measurement's too; ``excitation`` holds it
        (:class:`~napari_reflao.correction.ExcitationCalibration`, ``None`` when not measured).
        The SLM shows what it showed before (its record and its system correction). The
        stacks are taken without a system correction beneath the patterns.
    """
    from napari_reflao.correction._gate import check_correction

    j = int(np.asarray(microscope.exc_rad).size)
    exc, det = calibration_patterns(j, modes=modes)
    h_exc, h_det = heldout_patterns(j, n_heldout)
    for e, d in zip(np.concatenate([exc, h_exc]), np.concatenate([det, h_det]), strict=True):
        # every pattern through the gate before the first is displayed
        check_correction(e, d, layout=getattr(microscope, "layout", None),
                         cause="a calibration pattern's amplitude (amplitude_rad) too large "
                               "for this SLM")
    if excitation is True and getattr(microscope, "two_photon", None) is None:
        raise ValueError("excitation=True needs a two-photon detector (the excitation's own "
                         "aberration is measured on the two-photon signal of beads)")
    before = getattr(microscope, "counts", None)
    shown = (np.array(microscope.exc_rad, dtype=float), np.array(microscope.det_rad, dtype=float))
    system = getattr(microscope, "system_exc_rad", None)
    stacks = []
    all_exc, all_det = np.concatenate([exc, h_exc]), np.concatenate([det, h_det])
    try:
        if system is not None and np.any(system):  # the fit models the patterns alone
            microscope.set_system_correction(None)
        for i, (e, d) in enumerate(zip(all_exc, all_det, strict=True)):
            microscope.display(e, d)
            stacks.append(np.asarray(microscope.snap_stack()))
            if progress is not None:
                progress(f"pattern {i + 1}/{len(all_exc)}")
    finally:
        if system is not None and np.any(system):
            microscope.set_system_correction(system)
        microscope.display(*shown)
    frames_taken = len(stacks)
    rig_s = 0.0
    if before is not None and hasattr(microscope, "rig_time_s"):
        rig_s = float(microscope.rig_time_s(microscope.counts - before))
    s = np.stack(stacks)
    k = exc.shape[0]

    def step(it: int, chi2: float) -> None:
        if progress is not None:
            progress(f"fit step {it}: reduced chi-square {chi2:.3f}")

    layout = getattr(microscope, "layout", None)
    if layout is not None:  # the halves end where the SLM's pixels do (Imperfections.exc_window)
        start = (start if start is not None else RigProfile.typical()).with_slm_windows(layout)
    out = fit_rig_profile(s[:k], exc, det, start, heldout=(s[k:], h_exc, h_det),
                          progress=step, **fit_kwargs)
    out.frames = frames_taken
    out.rig_time_s = rig_s
    out.profile.fit.update(frames=frames_taken, rig_time_s=rig_s)
    measure = excitation if excitation is not None else (
        getattr(microscope, "two_photon", None) is not None
        and hasattr(microscope, "set_system_correction"))
    if measure and out.improved:
        from napari_reflao.correction._excitation import calibrate_excitation
        from napari_reflao.correction._twophoton import DarkFrameError

        try:
            exc_out = calibrate_excitation(microscope, out.profile, progress=progress)
        except DarkFrameError as e:
            if excitation:
                raise
            out.report.append(f"excitation static aberration not measured: {e}")
        else:
            out = _refit_with_excitation(out, exc_out, s, exc, det, k, (s[k:], h_exc, h_det),
                                         start, step, fit_kwargs)
            # the aberration as the written profile holds it (drawn through its registration)
            final = np.asarray(out.profile.imperfections.exc_static_rad, dtype=float)
            n = min(final.size, exc_out.exc_static_rad.size)
            exc_out.exc_static_rad[:] = 0.0
            exc_out.exc_static_rad[:n] = final[:n]
            out.excitation = exc_out
            out.two_photon_frames = exc_out.frames
            out.rig_time_s += exc_out.rig_time_s
            out.profile.fit.update(rig_time_s=out.rig_time_s,
                                   two_photon_frames=exc_out.frames)
            out.report.extend(exc_out.report)
    return out


def _pattern_kept(profile: RigProfile) -> RigProfile:
    """``profile`` with its excitation aberration drawn back through its own registration.

    The aberration is recorded in the pupil's frame from the pattern the two-photon search
    found (``fit["excitation"]["pattern_rad"]``); a refit that moves the excitation half's
    registration moves that frame, and the system correction stays the pattern found.
    """
    rec = profile.fit.get("excitation")
    if not isinstance(rec, dict) or "pattern_rad" not in rec:
        return profile
    modes = tuple(int(j) for j in rec["modes"])
    pattern = np.zeros(max(modes))
    pattern[np.asarray(modes) - 1] = rec["pattern_rad"]
    return profile.with_excitation_pattern(pattern, modes=modes, record=rec)


def _refit_with_excitation(first: RigCalibration, exc_out: Any, stacks: np.ndarray,
                           exc: np.ndarray, det: np.ndarray, k: int,
                           heldout: tuple[np.ndarray, np.ndarray, np.ndarray],
                           start: RigProfile | None, step: Any,
                           fit_kwargs: dict[str, Any]) -> RigCalibration:
    """The mirror stacks fitted again, the excitation's measured static aberration held.

    The first fit holds the excitation's own static aberration at the start's (none): a
    mirror sees only ``(-1)^m exc + det`` in the pupil, but through the off-conjugate SLM
    the excitation's part does move the stacks a little, and 0.3-0.6 rad RMS of it held at
    zero biases the geometry by 2-4 sigma (its linear "consider" term does not cover that).
    Held at what the two-photon search measured, the same stacks bring the parameters closer
    to their stated coverage (ten rigs: 0.61 / 0.88 within 1 / 2 sigma; docs/benchmarks.md).
    The prior stays centred on ``start``; the measured excitation part, its sigma and the
    curvature stay as :func:`calibrate_excitation` wrote them. Keeps the first fit where the
    refit explains the held-out patterns worse.
    """
    base = start if start is not None else RigProfile.typical()  # its SLM windows included
    held = base.with_excitation_static(np.asarray(exc_out.exc_static_rad, dtype=float),
                                       modes=tuple(exc_out.modes))
    try:
        refit = fit_rig_profile(stacks[:k], exc, det, held, heldout=heldout, progress=step,
                                **fit_kwargs)
    except RigCalibrationError:
        refit = None
    if refit is None or refit.heldout_reduced_chi2 > first.heldout_reduced_chi2 + 0.01:
        first.profile = exc_out.profile
        first.report.append("the refit with the excitation's aberration held explained the "
                            "held-out patterns no better: the first fit kept")
        return first
    measured = exc_out.profile
    fitted = dict(zip(refit.names, refit.values.tolist(), strict=True))
    sigma = {n: v for n, v in measured.sigma.items() if n.startswith("exc_static_rad")}
    sigma.update(refit.profile.sigma)
    fit = dict(measured.fit)
    fit.update(refit.profile.fit)
    refit.profile = _pattern_kept(replace(measured.with_values(fitted), sigma=sigma,
                                          unidentified=refit.profile.unidentified, fit=fit))
    refit.start, refit.start_values = first.start, first.start_values
    refit.start_heldout_reduced_chi2 = first.start_heldout_reduced_chi2
    refit.improved = refit.heldout_reduced_chi2 < refit.start_heldout_reduced_chi2
    refit.frames, refit.rig_time_s, refit.report = first.frames, first.rig_time_s, first.report
    refit.iterations += first.iterations
    refit.evaluations += first.evaluations
    refit.elapsed_s += first.elapsed_s
    refit.profile.fit["elapsed_s"] = refit.elapsed_s
    refit.report.append(f"refitted with the excitation's measured aberration held: held-out "
                        f"reduced chi-square {first.heldout_reduced_chi2:.4f} -> "
                        f"{refit.heldout_reduced_chi2:.4f}")
    return refit
