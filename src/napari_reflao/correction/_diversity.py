"""Two-photon phase diversity: the excitation aberration read from the images of the beads.

A two-photon frame of beads is more than its mean. Each bead's image is the excitation focus
squared, ``I_exc^2`` (:mod:`napari_reflao.optics.scanning`): the frame is the bead map
convolved with it. Its *shape* carries the excitation phase, the odd modes a mirror hides from
the cameras included (coma and trefoil make a bead's image lopsided). Only the sign of the even
modes is ambiguous in one frame (``phi(rho)`` and ``-phi(-rho)`` focus to the same intensity);
frames with known patterns added on the SLM (the *diversities*, here defocus) remove it.

The bead map is unknown (on a real sample the beads lie where they lie). Gonsalves' metric
eliminates it: for frames ``D_k = O S_k + noise`` (Fourier transforms; ``S_k`` the transform of
the modelled ``I_exc^2`` of frame ``k``, the object ``O`` common), the least-squares object for a
given phase is ``O = sum_k D_k conj(S_k) / (sum_k |S_k|^2 + gamma)``, and what is left to
minimise over the phase alone is

    ``L(a) = sum_f [ sum_k |D_k|^2 - |sum_k D_k conj(S_k)|^2 / (sum_k |S_k|^2 + gamma) ]``

(Gonsalves 1982; Paxman, Schulz & Fienup 1992). ``gamma`` is the noise-to-object power ratio
(shot noise is white: the frame's total counts over the object's power). The fit minimises
``L`` over the Zernike coefficients of the excitation's sample phase (pupil coordinates,
radians) with the differentiable forward model (:class:`~napari_reflao.optics.DifferentiableModel`:
the SLM half through its registration, the off-conjugate propagation, the beam's static
aberration), by L-BFGS from a start (the network's estimate, or zero: the SLM already shows the
best correction known). A common tilt moves every bead alike and is absorbed by the object: tip
and tilt are not fitted (nor do they change the two-photon signal of a plane).

The frames must be on the forward model's full-period focal grid (``2N x 2N`` pixels at pitch
``lambda / 4 NA``), as the simulated detector delivers them; a real scan is set to that pixel
size (docs/hardware.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics import Imperfections, OpticalParams, Sample

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["DiversityFit", "DiversityFitter", "diversity_fitter_for", "diversity_search"]

DEFAULT_MODES: tuple[int, ...] = tuple(range(4, 29))
"""Noll indices fitted by default: Z4..Z28 (tip and tilt are absorbed by the unknown object)."""


@dataclass
class DiversityFit:
    """The outcome of one phase-diversity fit (radians, Noll ``Z_1 .. Z_J``, pupil coordinates).

    Attributes
    ----------
    exc_rad
        Fitted excitation sample phase ``(J,)`` beyond what the SLM displayed (modes not fitted
        keep their start value; piston, tip and tilt 0 unless given in the start).
    start_rad
        Where the fit started.
    fitted_modes
        Noll indices fitted.
    cost, start_cost
        Gonsalves' metric at the end and at the start, as a fraction of the frames' power
        ``sum_k sum_f |D_k|^2`` (what no phase explains).
    iterations
        L-BFGS iterations.
    frames
        Frames fitted.
    elapsed_s
        Wall time (seconds).
    gamma
        The noise-to-object power ratio the metric used.
    """

    exc_rad: np.ndarray
    start_rad: np.ndarray
    fitted_modes: tuple[int, ...]
    cost: float
    start_cost: float
    iterations: int
    frames: int
    elapsed_s: float = 0.0
    gamma: float = 0.0


class DiversityFitter:
    """Fits the excitation phase to two-photon frames of beads taken with known SLM patterns.

    Parameters
    ----------
    params
        The rig's optics; ``pupil_size_px`` ``N`` sets the frame grid (``2N x 2N`` pixels at
        ``lambda / 4 NA``) and must match the frames.
    imperfections
        The rig's registrations, off-conjugate excitation SLM, beam and static aberrations
        (default :meth:`Imperfections.typical`).
    n_modes
        ``J``, modes per path.
    modes
        Noll indices fitted (default Z4..Z28 within ``J``).
    max_iterations
        Most L-BFGS iterations a fit takes.
    gamma
        The noise-to-object power ratio of Gonsalves' metric; default from the frames at each
        fit's start (:meth:`_gamma`: their shot noise against the object's power).
    device
        torch device for the model.
    """

    def __init__(
        self,
        params: OpticalParams | None = None,
        imperfections: Imperfections | None = None,
        n_modes: int = 28,
        *,
        modes: Sequence[int] | None = None,
        max_iterations: int = 60,
        gamma: float | None = None,
        device: Any = None,
    ) -> None:
        from napari_reflao.optics.differentiable import DifferentiableModel

        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
        if gamma is not None and not (math.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a number > 0 or None, got {gamma!r}")
        self.model = DifferentiableModel(params, imperfections, n_modes, device=device)
        self.n_modes = self.model.n_modes
        fitted = (tuple(j for j in DEFAULT_MODES if j <= self.n_modes) if modes is None
                  else tuple(int(j) for j in modes))
        bad = [j for j in fitted if not 2 <= j <= self.n_modes]
        if bad or not fitted:
            raise ValueError(f"modes must be Noll indices 2..{self.n_modes}, got {list(fitted)}")
        self.modes = fitted
        self.max_iterations = max_iterations
        self.gamma = gamma
        n = self.model.params.pupil_size_px
        self.frame_shape = (2 * n, 2 * n)
        size = 2 * n
        self._idx = (n - 1 - np.arange(size)) % size  # scanned_two_photon_image's kernel flip
        from napari_reflao.optics.metrics import _ideal_two_photon_sum

        self._ideal = float(_ideal_two_photon_sum(self.model.params))

    def _kernels(self, exc_slm_rad: Any, exc_rad: Any) -> Any:
        """Transforms ``S_k`` of the modelled bead images ``(K, 2N, N + 1)`` (complex)."""
        m = self.model
        torch = m.torch
        i = m.excitation_intensity(Sample(reflector="mirror"), exc_slm_rad=exc_slm_rad,
                                   exc_rad=exc_rad)
        idx = torch.as_tensor(self._idx, device=i.device)
        g = (i * i)[:, idx][:, :, idx] / self._ideal
        return torch.fft.rfft2(g.to(torch.float64))

    def fit(
        self,
        frames: Any,
        exc_slm_rad: Any,
        *,
        start_rad: Any = None,
        dark_counts_per_px: float = 0.0,
        modes: Sequence[int] | None = None,
    ) -> DiversityFit:
        """The excitation phase that explains ``frames`` taken with ``exc_slm_rad`` displayed.

        Parameters
        ----------
        frames
            ``(K, 2N, 2N)`` two-photon frames (counts) of the same beads, ``K >= 2`` with
            different patterns (one frame leaves the even modes' sign open).
        exc_slm_rad
            ``(K, J)`` what the excitation SLM half showed for each (radians, the SLM's own
            coordinates: everything it displays, a system correction included).
        start_rad
            Start of the excitation sample phase (radians, ``(J,)``; default zero).
        dark_counts_per_px
            Dark level subtracted from every pixel (counts).
        modes
            Noll indices fitted this time (default the fitter's :attr:`modes`).

        Returns
        -------
        DiversityFit
        """
        t0 = time.perf_counter()
        m = self.model
        torch = m.torch
        d = np.asarray(frames, dtype=np.float64)
        if d.ndim == 2:
            d = d[None]
        if d.ndim != 3 or tuple(d.shape[1:]) != self.frame_shape:
            raise ValueError(
                f"frames must have shape (K, {self.frame_shape[0]}, {self.frame_shape[1]}) (the "
                f"model's focal grid, pitch lambda / 4 NA), got {d.shape}")
        k = d.shape[0]
        slm = np.asarray(exc_slm_rad, dtype=float)
        if slm.ndim == 1:
            slm = np.broadcast_to(slm, (k, slm.size))
        if slm.shape[0] != k:
            raise ValueError(f"{k} frames but {slm.shape[0]} SLM patterns")
        if not np.all(np.isfinite(d)) or not np.all(np.isfinite(slm)):
            raise ValueError("frames and exc_slm_rad must be finite")
        start = np.zeros(self.n_modes)
        if start_rad is not None:
            st = np.asarray(start_rad, dtype=float).ravel()[: self.n_modes]
            start[: st.size] = st
        start[0] = 0.0
        counts = d.reshape(k, -1).sum(axis=1)
        data = torch.as_tensor(d - float(dark_counts_per_px), dtype=torch.float64,
                               device=m.tensor(0.0).device)
        dft = torch.fft.rfft2(data)  # (K, 2N, N + 1)
        # rfft2 holds half the plane: the columns 1..N-1 stand for two frequencies each
        w = torch.full(dft.shape[-1:], 2.0, dtype=torch.float64, device=dft.device)
        w[0] = 1.0
        if self.frame_shape[1] % 2 == 0:
            w[-1] = 1.0
        power = float((w * (dft.real**2 + dft.imag**2)).sum())
        if power <= 0:
            raise ValueError("the frames hold no light above the dark level")
        slm_t = m.tensor(slm)
        if self.gamma is not None:
            gamma = self.gamma
        else:
            with torch.no_grad():
                gamma = self._gamma(dft, w, counts, self._kernels(slm_t, m.tensor(start)))
        fitted = self.modes if modes is None else tuple(int(j) for j in modes)
        idx = torch.as_tensor([j - 1 for j in fitted], device=slm_t.device)
        base = m.tensor(start)
        x = torch.zeros(len(fitted), dtype=base.dtype, device=base.device,
                        requires_grad=True)

        def cost() -> Any:
            a = base.index_add(0, idx, x)
            s = self._kernels(slm_t, a)
            num = (dft * s.conj()).sum(0)
            den = (s.real**2 + s.imag**2).sum(0) + gamma
            return 1.0 - (w * (num.real**2 + num.imag**2) / den).sum() / power

        opt = torch.optim.LBFGS([x], lr=1.0, max_iter=self.max_iterations,
                                tolerance_grad=1e-9, tolerance_change=1e-10,
                                history_size=20, line_search_fn="strong_wolfe")
        with torch.no_grad():
            c0 = float(cost())

        def closure() -> Any:
            opt.zero_grad()
            c = cost()
            c.backward()
            return c

        opt.step(closure)
        with torch.no_grad():
            c1 = float(cost())
        a = start.copy()
        a[[j - 1 for j in fitted]] += x.detach().cpu().numpy().astype(float)
        its = int(opt.state[opt._params[0]].get("n_iter", 0))
        return DiversityFit(exc_rad=a, start_rad=start, fitted_modes=fitted, cost=c1,
                            start_cost=c0, iterations=its, frames=k,
                            elapsed_s=time.perf_counter() - t0, gamma=float(gamma))

    def _gamma(self, dft: Any, w: Any, counts: np.ndarray, s: Any) -> float:
        """Noise-to-object power ratio of the frames, at the start's kernels ``s``.

        Shot noise is white, of power the frame's counts at every frequency. The object's power
        is what is left of the frames' power once the noise is taken off, over the kernels'
        power, where the kernels carry most of it (``sum_k |S_k|^2`` above a tenth of its
        largest value). The value only weighs how far the object is trusted at frequencies
        where the bead images are weak; a point bead map has a flat spectrum.
        """
        torch = self.model.torch
        noise = float(np.mean(counts))
        ps = (s.real**2 + s.imag**2).sum(0)
        pd = (dft.real**2 + dft.imag**2).sum(0) - dft.shape[0] * noise
        strong = ps > 0.1 * ps.max()
        obj = float(torch.clamp(pd[strong], min=0).sum() / ps[strong].sum())
        return noise / max(obj, 1e-30)


def diversity_search(
    signal: Any,
    fitter: Any,
    start_rad: Any,
    *,
    max_measurements: int,
    modes: Sequence[int] | None = None,
    diversity_rad: float = 1.0,
    diversity_mode: int = 4,
    fit_frames: int = 8,
    patience: int = 2,
    shown: Any = None,
    to_slm: np.ndarray | None = None,
    dark_counts_per_px: float | None = None,
    prior_frames: Sequence[tuple[Any, Any]] | None = None,
) -> Any:
    """Correct the excitation from two-photon frames of beads: fit, display, measure, repeat.

    The first round takes a frame at the current correction ``c`` and one at each of
    ``c +/- d Z_k`` (the diversity: ``diversity_rad`` of Noll ``diversity_mode``); later rounds
    one diversity frame, alternating in sign. Each round fits the excitation phase to the last
    ``fit_frames`` frames and any ``prior_frames`` (:meth:`DiversityFitter.fit`, each with what
    the SLM showed), from the estimate that gave the best correction so far, and moves ``c`` by
    the fitted change, drawn through the excitation half's registration. The next frame
    measures the move: one that lowered the two-photon signal (the frame's mean) is taken back
    -- its frames stay as data -- and after ``patience`` such rounds in a row the search ends.
    So the result is never below the start by more than one frame's noise.

    Parameters
    ----------
    signal
        :class:`~napari_reflao.correction.TwoPhotonSignal` of the microscope (its gate, dark
        level and frame counting; :meth:`~napari_reflao.correction.TwoPhotonSignal.frame`).
    fitter
        The :class:`DiversityFitter` of this rig (its frame grid must be the detector's), or
        ``frame_shape -> DiversityFitter`` (:meth:`Corrector.diversity_fitter
        <napari_reflao.correction.Corrector.diversity_fitter>`), called with the first frame's.
    start_rad
        The excitation half's record to start from (radians, ``(J,)`` or longer).
    max_measurements
        Two-photon frames in all (at least 4: the first round and the check of its move).
    modes
        Noll indices fitted (default the fitter's, Z4..Z28: the bead images see every mode).
    diversity_rad, diversity_mode
        The known pattern added for the diversity frames (radians, Noll index).
    fit_frames
        Most frames (the latest) one fit reads (>= 3): the fit's cost grows with them.
    patience
        Rounds in a row whose move lowered the signal before the search ends (>= 1).
    shown
        ``record -> displayed`` (radians): what the SLM shows for a record (the system
        correction beneath it, :meth:`Microscope.exc_shown`); default the record itself.
    to_slm
        ``(J, J)`` pupil -> SLM coefficients of the excitation half's registration (default
        :func:`~napari_reflao.optics.zernike.pupil_to_slm_matrix` of the fitter's model: the
        fit speaks of the pupil, the SLM of its own coordinates).
    dark_counts_per_px
        Dark level (counts; default the signal's).
    prior_frames
        ``(frame, record)`` pairs taken before on the same beads (counts on the detector's
        grid; the excitation record displayed, radians), e.g. the probes of a curvature round
        (:attr:`TwoPhotonSignal.recorded <napari_reflao.correction.TwoPhotonSignal>`): every
        fit reads them beside its own latest ``fit_frames``. Each probe is a known pattern,
        so they are diversity frames in many modes at once; they cost no frame here (not
        counted in ``max_measurements``) but lengthen every fit in proportion.

    Returns
    -------
    SensorlessResult
        ``correction_rad`` the best record measured (displayed when this returns),
        ``metric_history`` the best measured signal after each round, ``history`` every
        correction measured; the :class:`DiversityFit` of every round in its ``fits``.

    Raises
    ------
    ValueError
        For a bad argument, before the first frame.
    """
    from napari_reflao.correction._sensorless import SensorlessResult

    t0 = time.perf_counter()
    budget = int(max_measurements)
    if budget < 4:
        raise ValueError(f"the diversity search needs at least 4 two-photon frames (a centre, "
                         f"two diversities and the check of the move), got {budget}")
    if not (math.isfinite(diversity_rad) and 0 < diversity_rad <= 3):
        raise ValueError(f"diversity_rad must be in (0, 3] radians, got {diversity_rad!r}")
    if int(fit_frames) < 3:
        raise ValueError(f"fit_frames must be >= 3 (a centre and two diversities), got "
                         f"{fit_frames}")
    if int(patience) < 1:
        raise ValueError(f"patience must be >= 1, got {patience}")
    if int(diversity_mode) < 2:
        raise ValueError(f"diversity_mode must be a Noll index >= 2, got {diversity_mode}")
    c = np.asarray(start_rad, dtype=float).copy()
    show = (lambda rec: np.asarray(rec, dtype=float)) if shown is None else shown
    dark = signal.dark_counts_per_px if dark_counts_per_px is None else float(dark_counts_per_px)
    frames: list[np.ndarray] = []
    patterns: list[np.ndarray] = []
    prior: list[np.ndarray] = []
    prior_shown: list[np.ndarray] = []
    for frame, record in prior_frames or ():
        prior.append(np.asarray(frame, dtype=np.float64))
        prior_shown.append(np.asarray(show(record), dtype=float))

    def take(rec: np.ndarray) -> float:
        frame, value = signal.frame(rec)
        frames.append(np.asarray(frame, dtype=np.float64))
        patterns.append(np.asarray(show(rec), dtype=float))
        return float(value)

    best = take(c)  # the start, measured: also the first frame of the fit
    made = fitter if isinstance(fitter, DiversityFitter) else fitter(frames[0].shape)
    j_max = made.n_modes
    if not 2 <= int(diversity_mode) <= j_max:
        signal.display_record(c)
        raise ValueError(f"diversity_mode must be a Noll index 2..{j_max}, got {diversity_mode}")
    if any(f.shape != frames[0].shape for f in prior):
        signal.display_record(c)
        raise ValueError(f"prior_frames must be frames of this detector, "
                         f"{frames[0].shape[1]} x {frames[0].shape[0]} pixels, got "
                         f"{sorted({f.shape for f in prior} - {frames[0].shape})}")
    fitted = None if modes is None else tuple(int(j) for j in modes)
    size = max(c.size, j_max)
    c = np.concatenate([c, np.zeros(size - c.size)])
    if to_slm is None:
        from napari_reflao.optics.zernike import pupil_to_slm_matrix

        to_slm = pupil_to_slm_matrix(made.model.imperfections.exc_registration, j_max)
    m = np.asarray(to_slm, dtype=float)[:j_max, :j_max]
    r = np.linalg.pinv(m)  # SLM -> pupil

    def pattern(p: np.ndarray) -> np.ndarray:
        out = np.zeros(j_max)
        out[: min(p.size, j_max)] = p[:j_max]
        return out

    def diversity(sign: float) -> np.ndarray:
        p = c.copy()
        p[int(diversity_mode) - 1] += sign * float(diversity_rad)
        return p

    best_c = c.copy()
    history = [c.copy()]
    metrics = [best]
    fits: list[DiversityFit] = []
    used, sign, misses = 1, 1.0, 0
    best_estimate: np.ndarray | None = None
    while misses < int(patience):
        need = 2 if not fits else 1  # diversity frames this round
        if used + need + 1 > budget:
            break
        for _ in range(need):
            take(diversity(sign))
            sign = -sign
            used += 1
        implied = -(r @ pattern(np.asarray(show(c), dtype=float)))  # what c would cancel
        keep = slice(-int(fit_frames), None)
        fit = made.fit(np.array(prior + frames[keep]),
                       np.array([pattern(p) for p in prior_shown + patterns[keep]]),
                       start_rad=implied if best_estimate is None else best_estimate,
                       dark_counts_per_px=dark, modes=fitted)
        fits.append(fit)
        step = m @ (fit.exc_rad - implied)
        step[0] = 0.0
        proposal = c.copy()
        proposal[:j_max] -= step
        value = take(proposal)
        used += 1
        history.append(proposal.copy())
        metrics.append(max(value, best))
        if value >= best:
            best, best_c, best_estimate, misses = value, proposal.copy(), fit.exc_rad, 0
        else:
            misses += 1  # taken back; its frames stay as data
        c = best_c.copy()
    signal.display_record(best_c)
    res = SensorlessResult(correction_rad=best_c, metric=best, measurements=used,
                           history=np.array(history), metric_history=metrics,
                           elapsed_s=time.perf_counter() - t0)
    res.fits = fits  # type: ignore[attr-defined]
    return res


def diversity_fitter_for(optical_params: Any, n_modes: int, frame_shape: Sequence[int], *,
                         rig: Any = None, **kwargs: Any) -> DiversityFitter:
    """A :class:`DiversityFitter` of a model's instrument (or a calibrated rig) and a frame grid.

    ``optical_params``: a model's recorded optics (:attr:`ModelSpec.optical_params
    <napari_reflao.network.ModelSpec>`), or ``None`` for the defaults; ``rig`` a
    :class:`~napari_reflao.optics.RigProfile` (as its patterns see it: ``as_corrected``) whose
    registrations, SLM distance, beam and static aberrations the fit models instead.
    ``frame_shape``: the two-photon detector's ``(2N, 2N)`` (pixels at ``lambda / 4 NA``), which
    sets the pupil grid ``N``. ``kwargs`` go to :class:`DiversityFitter`.
    """
    from dataclasses import replace

    from napari_reflao.optics.parameters import optics_from_plain

    rows, cols = (int(v) for v in frame_shape)
    if rows != cols or rows % 2 or rows < 32:
        raise ValueError(
            f"a two-photon frame of {cols} x {rows} pixels cannot be fitted: the diversity fit "
            "needs a square frame of an even side >= 32 on the forward model's focal grid "
            "(pixel lambda / 4 NA, side 2N); set the scan to that (docs/hardware.md)")
    if rig is not None:
        params, imperfections = rig.params, rig.imperfections
    else:
        built = optics_from_plain(optical_params) if optical_params is not None else {}
        params = built.get("params", OpticalParams())
        imperfections = built.get("imperfections")
    # the cameras play no part in a two-photon frame: keep their field inside the period
    n = rows // 2
    fits = int(n / 2 / params.camera_pitch) // 2 * 2
    params = replace(params, pupil_size_px=n,
                     camera_size_px=max(16, min(params.camera_size_px, fits)))
    return DiversityFitter(params, imperfections, n_modes, **kwargs)
