"""The excitation beam's own aberration: measured once per rig by the two-photon search.

What a mirror returns carries ``(-1)^m exc + det`` of each path's static aberration, a guide
star only the detection path's; neither says what the *excitation* beam brings to the focus on
its own (the laser, the optics before the SLM, the objective). On most rigs that is the
largest part of what the correction leaves (0.4-0.6 rad RMS on rigs drawn around typical:
a two-photon signal of 0.65-0.75 with a flat SLM, docs/benchmarks.md). The two-photon signal
sees it directly: on a calibration sample without aberration of its own (fluorescent beads on
the mirror at the focus, or a thin fluorescent film), modal sensorless search over the static
modes finds the SLM pattern that cancels it. The profile records the aberration in the
objective pupil's frame, where the physics holds it (``exc_static_rad``: the pattern drawn back
through the half's fitted registration, :meth:`RigProfile.with_excitation_pattern`), keeping
what a mirror sees unchanged; every correction then shows the pattern beneath its own
(:meth:`napari_reflao.acquisition.Microscope.use_rig`, the profile's system correction).

Its one-sigma uncertainty per mode has two parts: the photon noise of the last round's
parabolas and repeated frames, and the search's own error -- the coupling of the modes, what
the pattern cannot hold of a shifted or scaled aberration, the earlier rounds -- measured by
replaying the same search on the measured rig's model (:func:`replay_excitation_search`, no rig
time). On ten rigs drawn at random the photon noise alone covered 36 % of the errors within one
sigma; with the replays (their offset taken out, their scatter added) 0.60-0.65 within one
sigma and 0.84-0.85 within two, the error 2-4x smaller (docs/benchmarks.md).

At that optimum the same beads then give the rig's **curvature of the two-photon signal** per
mode (:func:`~napari_reflao.correction.calibrate_curvature`, ``2N + 1`` frames), which the
curvature searches need: a Gaussian beam on the SLM or a shifted, scaled half make it 0.6-1.2x
the simulator's typical values, and a search with the wrong curvature steps short or long
(docs/benchmarks.md). The profile records it (:attr:`RigProfile.two_photon_curvature`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.correction._gate import DEFAULT_BOUNDS, CorrectionBounds
from napari_reflao.correction._hybrid_search import curvature_span
from napari_reflao.correction._sensorless import modal_sensorless
from napari_reflao.correction._twophoton import TwoPhotonSignal
from napari_reflao.optics import RigProfile
from napari_reflao.optics.profile import STATIC_MODES

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = ["REPLAYS", "ExcitationCalibration", "ExcitationReplay", "calibrate_excitation",
           "excitation_min_frames", "measure_curvature", "replay_excitation_search"]

#: Frames of the centre repeated in the last round (the noise of one measurement).
REPEATS = 3

#: Modes whose two-photon curvature :func:`calibrate_excitation` measures by default: Z4..Z28,
#: every mode a curvature search may step (the hybrid's blind modes, the guide stars' Z4-Z21).
CURVATURE_MODES = tuple(range(4, 29))

#: Bias of the curvature measurement (radians): the searches' own (``bias_rad`` 0.7).
CURVATURE_BIAS_RAD = 0.7


def measure_curvature(signal: Callable[[np.ndarray], float], n_modes: int,
                      modes: Sequence[int] = CURVATURE_MODES, *,
                      bias_rad: float = CURVATURE_BIAS_RAD,
                      start_rad: np.ndarray | None = None) -> dict[int, float]:
    """The two-photon curvature ``{noll: k_j}`` (per rad^2) of ``modes`` at ``start_rad``.

    :func:`~napari_reflao.correction.calibrate_curvature` (``2N + 1`` frames of ``signal``)
    with only the modes that showed a maximum kept (finite ``k_j > 0``): what a profile's
    :meth:`RigProfile.with_two_photon_curvature` records. ``start_rad``: the optimum (radians,
    ``(J,)``; default zero, the flat pattern above the system correction).
    """
    from napari_reflao.correction._search import calibrate_curvature

    cal = calibrate_curvature(signal, n_modes, list(modes), bias_rad=bias_rad,
                              start_rad=start_rad)
    return {j: k for j, k in zip(cal.modes, cal.curvature_per_rad2, strict=True)
            if math.isfinite(k) and k > 0}


def excitation_min_frames(n_modes_searched: int, rounds: int = 2,
                          n_curvature_modes: int = len(CURVATURE_MODES)) -> int:
    """Two-photon frames :func:`calibrate_excitation` takes at most for ``N`` modes.

    ``rounds`` modal rounds of ``2N + 1`` measurements plus their accept checks (at most 2
    each), the measured last round (``2N`` probes, :data:`REPEATS` centre frames) and its
    accept check (at most 2); then the curvature of ``n_curvature_modes`` modes at the
    optimum (``2M + 1``; default :data:`CURVATURE_MODES`' 25: 51 frames; 0: not measured).
    """
    n, m = int(n_modes_searched), int(n_curvature_modes)
    return 1 + rounds * (2 * n + 2) + 2 * n + REPEATS + 2 + (2 * m + 1 if m > 0 else 0)


@dataclass
class ExcitationCalibration:
    """What :func:`calibrate_excitation` measured.

    Attributes
    ----------
    profile
        The profile with the excitation's static aberration measured (``exc_static_rad``,
        its ``sigma`` per mode, ``fit["excitation"]``); what a mirror sees is unchanged.
    exc_static_rad, sigma_rad
        The measured aberration, in the objective pupil's frame (the pattern found drawn back
        through the profile's excitation registration), and its one-sigma uncertainty (the
        photon noise and the search's own error), ``(J,)`` radians (zeros / NaN outside
        ``modes``).
    modes
        The Noll indices searched.
    correction_rad
        What the search found on top of the start profile's system correction, ``(J,)``
        radians (before the replays' offset is taken out).
    signal_before, signal_after
        The two-photon metric (mean counts per pixel above dark) with the start profile's
        system correction and with the new one.
    frames
        Two-photon frames taken (every probe, repeat and accept check).
    rig_time_s
        What they cost on the rig (seconds; the microscope's timing), 0 when unknown.
    elapsed_s
        Wall time (seconds).
    curvature
        The two-photon curvature measured at the optimum, ``{noll: k_j}`` per rad^2 (only
        the modes that showed a maximum), or ``None`` when not measured.
    curvature_frames
        Two-photon frames that took (included in ``frames``).
    photon_sigma_rad
        The part of ``sigma_rad`` that is the last round's photon noise alone, ``(J,)``
        radians.
    replay
        The search replayed on the measured rig's model (:func:`replay_excitation_search`):
        its own error, which ``sigma_rad`` includes; ``None`` with ``replays=0``.
    """

    profile: RigProfile
    exc_static_rad: np.ndarray
    sigma_rad: np.ndarray
    modes: tuple[int, ...]
    correction_rad: np.ndarray
    signal_before: float
    signal_after: float
    frames: int
    rig_time_s: float = 0.0
    elapsed_s: float = 0.0
    report: list[str] = field(default_factory=list)
    curvature: dict[int, float] | None = None
    curvature_frames: int = 0
    photon_sigma_rad: np.ndarray | None = None
    replay: ExcitationReplay | None = None

    @property
    def gain(self) -> float:
        """``signal_after / signal_before``."""
        return self.signal_after / self.signal_before if self.signal_before > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        """Plain data (what the profile's ``fit["excitation"]`` records)."""
        idx = [j - 1 for j in self.modes]
        return {
            "modes": list(self.modes),
            "exc_static_rad": [float(self.exc_static_rad[i]) for i in idx],
            "sigma_rad": [float(self.sigma_rad[i]) for i in idx],
            "rms_rad": float(np.sqrt(np.sum(self.exc_static_rad[idx] ** 2))),
            "signal_before": float(self.signal_before),
            "signal_after": float(self.signal_after),
            "frames": int(self.frames),
            "rig_time_s": float(self.rig_time_s),
            "curvature_frames": int(self.curvature_frames),
            **({} if self.photon_sigma_rad is None else {
                "photon_sigma_rad": [float(self.photon_sigma_rad[i]) for i in idx]}),
            **({} if self.replay is None else {"replay": self.replay.to_dict(self.modes)}),
        }


def _vertex(b: float, y0: float, yp: float, ym: float) -> tuple[float, float, float, float]:
    """Vertex of the log-parabola through ``(-b, ym), (0, y0), (b, yp)`` and its partials.

    Returns ``(a, da/dyp, da/dym, da/dy0)``; ``a`` is NaN where the three show no maximum.
    """
    k = yp + ym - 2 * y0
    if not k < 0:
        return math.nan, math.nan, math.nan, math.nan
    d = ym - yp
    a = b * d / (2 * k)
    return a, -b / (2 * k) - b * d / (2 * k * k), b / (2 * k) - b * d / (2 * k * k), b * d / (k * k)


@dataclass
class _Search:
    """What one measured excitation search found (:func:`_measured_search`)."""

    correction_rad: np.ndarray  # (J,) on top of what was shown at its start
    sigma_rad: np.ndarray  # (J,) photon noise of the last round, the pattern's frame; NaN off
    noise: float  # relative noise of one frame at the end (std of log of the repeats)
    signal_start: float
    signal_end: float


def _measured_search(signal: Callable[[np.ndarray], float], n: int, modes: tuple[int, ...],
                     bias_rad: float, rounds: int,
                     progress: Callable[[str], None] | None = None) -> _Search:
    """Modal search over ``modes``, then the measured last round (vertices and their noise).

    ``rounds`` rounds of :func:`~napari_reflao.correction.modal_sensorless` at ``bias_rad``;
    then :data:`REPEATS` frames of the centre (the noise of one frame), each mode's
    log-parabola at half the bias, and the step to the vertices kept where a frame shows it
    better. ``signal`` displays a correction (``(J,)`` radians) and returns the metric.
    """
    res = modal_sensorless(signal, n, list(modes), bias_rad=bias_rad, rounds=int(rounds))
    if progress is not None:
        gain = res.metric / res.metric_history[0]
        progress(f"search: {res.measurements} frames, signal x{gain:.2f}")
    c = res.correction_rad.copy()
    repeats = [signal(c) for _ in range(REPEATS)]
    logs = np.log(np.maximum(repeats, 1e-12))
    y0 = float(np.mean(logs))
    sigma_y = float(np.std(logs, ddof=1)) if REPEATS > 1 else 0.0
    b = bias_rad / 2
    step = np.zeros(n)
    sigma = np.full(n, np.nan)
    for j in modes:
        e = np.zeros(n)
        e[j - 1] = b
        yp = math.log(max(signal(c + e), 1e-12))
        ym = math.log(max(signal(c - e), 1e-12))
        a, dp, dm, d0 = _vertex(b, y0, yp, ym)
        if math.isnan(a) or abs(a) > b:  # no maximum within the probes: no better than b
            step[j - 1] = 0.0
            sigma[j - 1] = b
            continue
        step[j - 1] = a
        sigma[j - 1] = sigma_y * math.sqrt(dp * dp + dm * dm + d0 * d0 / REPEATS)
    centre = float(np.exp(y0))
    trial = signal(c + step)
    if trial > centre:
        c, final = c + step, trial
    else:
        final = centre
    return _Search(correction_rad=c, sigma_rad=sigma, noise=sigma_y,
                   signal_start=float(res.metric_history[0]), signal_end=float(final))


#: Replays of the search on the measured rig's model that :func:`calibrate_excitation` makes.
REPLAYS = 8


@dataclass
class ExcitationReplay:
    """The excitation search replayed on a model of the rig (:func:`replay_excitation_search`).

    Attributes
    ----------
    errors_rad
        ``(R, J)``: each replay's measured aberration minus the model's, the pupil's frame,
        radians (zero outside the modes searched).
    bias_rad, scatter_rad
        Their mean and standard deviation per mode, ``(J,)`` radians (NaN outside the modes).
    evaluations
        Model evaluations (the replays' frames; no rig time).
    elapsed_s
        Wall time (seconds).
    """

    errors_rad: np.ndarray
    bias_rad: np.ndarray
    scatter_rad: np.ndarray
    evaluations: int
    elapsed_s: float

    def to_dict(self, modes: Sequence[int]) -> dict[str, Any]:
        """Plain data over ``modes`` (what ``fit["excitation"]["replay"]`` records)."""
        idx = [int(j) - 1 for j in modes]
        return {"replays": int(self.errors_rad.shape[0]),
                "bias_rad": [float(self.bias_rad[i]) for i in idx],
                "scatter_rad": [float(self.scatter_rad[i]) for i in idx],
                "evaluations": int(self.evaluations), "elapsed_s": float(self.elapsed_s)}


def replay_excitation_search(
    profile: RigProfile,
    system_rad: np.ndarray,
    modes: Sequence[int],
    *,
    bias_rad: float = 0.5,
    rounds: int = 2,
    noise: float = 0.0,
    replays: int = REPLAYS,
    seed: int = 0,
    pupil_size_px: int = 64,
) -> ExcitationReplay:
    """The search's own error: :func:`calibrate_excitation`'s search replayed on a model.

    The model is ``profile`` (its excitation aberration ``exc_static_rad`` in the pupil's
    frame, its registration, beam, SLM windows and off-conjugate distance) on a
    ``pupil_size_px`` grid; its metric is the two-photon signal of a fluorescent plane
    (:func:`~napari_reflao.optics.two_photon_signal`: what beads on a mirror sum to), with
    ``system_rad`` (``(J,)`` radians, the start's system correction) beneath each probe, and a
    frame's relative noise ``noise`` (the rig's, at the optimum; it grows as
    ``1 / sqrt(signal)`` below). Each replay searches ``modes`` from ``system_rad`` as the rig
    did and draws its result back to the pupil's frame through ``profile``'s registration;
    its error against ``profile``'s own aberration is what the search brings beyond its last
    round's photon noise -- the coupling of the modes, the aberration the pattern cannot hold
    (the half's shift and scale move part of it beyond ``modes``) and the earlier rounds.

    On twenty rigs drawn at random (docs/benchmarks.md) the replays' scatter was 0.8-2.2
    times the last round's photon noise and their mean offset 0.004-0.10 rad RMS (median
    0.025); eight replays took 0.6-1.0 s of one core. Seeded (``seed``): the same profile
    gives the same figures.
    """
    from napari_reflao.optics import ForwardModel
    from napari_reflao.optics.metrics import two_photon_signal

    mode_list = tuple(sorted({int(j) for j in modes}))
    if not mode_list or mode_list[0] < 2:
        raise ValueError(f"modes must be Noll indices >= 2, got {list(modes)}")
    if isinstance(replays, bool) or int(replays) < 2:
        raise ValueError(f"replays must be >= 2 (a scatter needs two), got {replays}")
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite relative noise >= 0, got {noise}")
    t0 = time.perf_counter()
    system = np.asarray(system_rad, dtype=float)
    e = np.asarray(profile.imperfections.exc_static_rad, dtype=float)
    n = max(system.size, e.size, mode_list[-1])
    shown = np.zeros(n)
    shown[: system.size] = system
    truth = np.zeros(n)
    truth[: e.size] = e
    px = int(pupil_size_px)
    # the cameras play no part in the two-photon signal: their field is cut to fit the grid
    cam = min(profile.params.camera_size_px,
              2 * int(px / 2 / profile.params.camera_pitch / 2))
    model = ForwardModel(replace(profile.params, pupil_size_px=px, camera_size_px=max(16, cam)),
                         profile.imperfections, n_modes=n)
    idx = np.asarray(mode_list) - 1
    k_inv = np.linalg.inv(profile.excitation_map(mode_list))
    best = profile.system_correction_rad
    reference = np.zeros(n)
    reference[: best.size] = best[:n]
    level = float(two_photon_signal(model, reference))
    gen = np.random.default_rng(seed)
    evaluations = 0

    def metric(c: np.ndarray) -> float:
        nonlocal evaluations
        evaluations += 1
        t = float(two_photon_signal(model, shown + c))
        rel = noise * math.sqrt(level / max(t, 1e-12))
        return max(t * (1.0 + rel * float(gen.standard_normal())), 1e-12)

    errors = np.zeros((int(replays), n))
    for r in range(int(replays)):
        found = _measured_search(metric, n, mode_list, bias_rad, int(rounds))
        pattern = shown[idx] + found.correction_rad[idx]
        errors[r, idx] = -(k_inv @ pattern) - truth[idx]
    bias = np.full(n, np.nan)
    scatter = np.full(n, np.nan)
    bias[idx] = errors[:, idx].mean(axis=0)
    scatter[idx] = errors[:, idx].std(axis=0, ddof=1)
    return ExcitationReplay(errors_rad=errors, bias_rad=bias, scatter_rad=scatter,
                            evaluations=evaluations, elapsed_s=time.perf_counter() - t0)


def calibrate_excitation(
    microscope: Any,
    profile: RigProfile | None = None,
    *,
    modes: Sequence[int] = STATIC_MODES,
    bias_rad: float = 0.5,
    rounds: int = 2,
    bounds: CorrectionBounds = DEFAULT_BOUNDS,
    progress: Callable[[str], None] | None = None,
    curvature_modes: Sequence[int] | None = CURVATURE_MODES,
    curvature_bias_rad: float = CURVATURE_BIAS_RAD,
    replays: int = REPLAYS,
    debias: bool = True,
) -> ExcitationCalibration:
    """Measure the excitation beam's static aberration with the two-photon search.

    Parameters
    ----------
    microscope
        A :class:`napari_reflao.acquisition.Microscope` with a two-photon detector and a
        calibration sample at the focus that has no aberration of its own (fluorescent beads on
        the mirror of the rig calibration; on the simulated rig ``Reflector`` "Beads on
        mirror", no layer, ``MirrorZ_um`` 0).
    profile
        The rig's profile (default typical). Its current system correction is shown while
        searching, so a second calibration measures what the first left.
    modes
        Noll indices searched (default Z5..Z15, the static modes of a profile; tip, tilt and
        defocus move the focus, they are no aberration of a plane's signal).
    bias_rad
        Bias of the search (radians), about the aberration expected per mode.
    rounds
        Modal rounds (``2N + 1`` frames each) before the measured last round.
    bounds
        The gate every probe passes (:class:`~napari_reflao.correction.CorrectionBounds`).
    progress
        Called with one line of text per round.
    curvature_modes
        Noll indices whose two-photon curvature is then measured at the optimum found
        (``2N + 1`` frames; default Z4..Z28, 51 frames; ``None`` or empty: not measured).
        Modes beyond the microscope's are left out.
    curvature_bias_rad
        Bias of that measurement (radians; default 0.7, the searches' own).
    replays
        Replays of the search on the measured rig's model (:func:`replay_excitation_search`,
        no rig time; default :data:`REPLAYS`): their scatter is the search's own error, added
        to the last round's photon noise in ``sigma_rad``. ``0``: photon noise alone (an
        underestimate: on ten rigs it covered 36 % of the errors within one sigma).
    debias
        Take the replays' mean offset out of the result (default): it is mostly the search's
        unfinished convergence (two rounds over coupled modes), so the system correction shown
        is the pattern found moved by it. ``False``: the pattern found as it is, the offset
        counted in ``sigma_rad`` instead.

    Returns
    -------
    ExcitationCalibration
        The SLM shows what it showed before (its record and its system correction); show the
        new one with ``microscope.use_rig(result.profile)``.

    Raises
    ------
    ValueError
        Without a two-photon detector, for a microscope that cannot show a system correction,
        or for bad arguments -- before the first frame.
    napari_reflao.correction.DarkFrameError
        When the first frame holds no fluorescence (no beads at the focus, laser or PMT off).
    """
    start = profile if profile is not None else RigProfile.typical()
    mode_list = tuple(sorted({int(j) for j in modes}))
    j_all = max(int(np.asarray(microscope.exc_rad).size), max(mode_list, default=0),
                len(start.imperfections.exc_static_rad))
    if not mode_list or mode_list[0] < 2:
        raise ValueError(f"modes must be Noll indices >= 2 (e.g. 5..15), got {list(modes)}")
    if not (math.isfinite(bias_rad) and bias_rad > 0):
        raise ValueError(f"bias_rad must be a finite number of radians > 0, got {bias_rad}")
    if isinstance(rounds, bool) or int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if isinstance(replays, bool) or int(replays) < 0 or int(replays) == 1:
        raise ValueError(f"replays must be 0 (photon noise alone) or >= 2, got {replays}")
    curv_modes = tuple(sorted({int(j) for j in (curvature_modes or ())
                               if int(j) <= int(np.asarray(microscope.exc_rad).size)}))
    if curv_modes and curv_modes[0] < 2:
        raise ValueError(f"curvature_modes must be Noll indices >= 2 (e.g. 4..28), got "
                         f"{list(curvature_modes or ())}")
    if curv_modes and not (math.isfinite(curvature_bias_rad) and curvature_bias_rad > 0):
        raise ValueError(f"curvature_bias_rad must be a finite number of radians > 0, got "
                         f"{curvature_bias_rad}")
    if not hasattr(microscope, "set_system_correction"):
        raise ValueError("this microscope cannot show a system correction beneath its patterns "
                         "(napari_reflao.acquisition.Microscope can)")
    signal = TwoPhotonSignal(microscope, bounds=bounds)  # ValueError without a detector
    t0 = time.perf_counter()
    counts_before = getattr(microscope, "counts", None)
    shown = (np.array(microscope.exc_rad, dtype=float), np.array(microscope.det_rad, dtype=float))
    system_before = np.array(microscope.system_exc_rad, dtype=float)
    n = j_all
    idx = np.array(mode_list) - 1
    try:
        microscope.use_rig(start)
        microscope.display(np.zeros(n), shown[1])
        found = _measured_search(signal, n, mode_list, bias_rad, int(rounds), progress)
        c = found.correction_rad
        if progress is not None:
            progress(f"last round: {signal.measurements} frames in all")
        curvature, curvature_frames = None, 0
        if curv_modes:
            before_curv = signal.measurements
            curvature = measure_curvature(signal, n, curv_modes, bias_rad=curvature_bias_rad,
                                          start_rad=c)
            curvature_frames = signal.measurements - before_curv
            if progress is not None:
                progress(f"two-photon curvature of Z{curv_modes[0]}-Z{curv_modes[-1]}: "
                         f"{curvature_frames} frames")
    finally:
        microscope.set_system_correction(system_before)
        microscope.display(*shown)
    rig_s = 0.0
    if counts_before is not None and hasattr(microscope, "rig_time_s"):
        rig_s = float(microscope.rig_time_s(microscope.counts - counts_before))
    # The pattern that cancels the beam's aberration: the start's system correction and what
    # the search found on top; the aberration itself is drawn back to the pupil's frame
    system_start = np.zeros(n)
    system_start[: min(n, start.system_correction_rad.size)] = start.system_correction_rad[:n]
    pattern = system_start.copy()
    pattern[idx] += c[idx]
    photon = start.pattern_sigma_to_pupil(found.sigma_rad, mode_list)
    out_sigma = photon.copy()
    replay = None
    if replays:
        replay = replay_excitation_search(
            start.with_excitation_pattern(pattern, photon, modes=mode_list), system_start,
            mode_list, bias_rad=bias_rad, rounds=int(rounds), noise=found.noise,
            replays=int(replays))
        spread = replay.scatter_rad[idx]
        if debias:  # the search's own offset taken out; its estimate's noise added
            pattern[idx] += start.excitation_map(mode_list) @ replay.bias_rad[idx]
            out_sigma[idx] = np.sqrt(photon[idx] ** 2 + spread**2 * (1 + 1 / int(replays)))
        else:
            out_sigma[idx] = np.sqrt(photon[idx] ** 2 + spread**2
                                     + replay.bias_rad[idx] ** 2)
        if progress is not None:
            progress(f"the search replayed {replays} times on the fitted rig: its own error "
                     f"{float(np.sqrt(np.sum(spread**2))):.3f} rad RMS, its offset "
                     f"{float(np.sqrt(np.sum(replay.bias_rad[idx] ** 2))):.3f} rad RMS"
                     + (" (taken out)" if debias else ""))
    measured_profile = start.with_excitation_pattern(pattern, out_sigma, modes=mode_list)
    measured = np.zeros(n)
    e = np.asarray(measured_profile.imperfections.exc_static_rad, dtype=float)
    measured[: min(n, e.size)] = e[:n]
    result = ExcitationCalibration(
        profile=start, exc_static_rad=measured, sigma_rad=out_sigma, modes=mode_list,
        correction_rad=c, signal_before=found.signal_start, signal_after=found.signal_end,
        frames=int(signal.measurements), rig_time_s=rig_s,
        elapsed_s=time.perf_counter() - t0, curvature=curvature or None,
        curvature_frames=curvature_frames, photon_sigma_rad=photon, replay=replay)
    result.profile = start.with_excitation_pattern(pattern, out_sigma, modes=mode_list,
                                                   record=result.to_dict())
    result.report.append(
        f"excitation static aberration: {result.to_dict()['rms_rad']:.3f} rad RMS over "
        f"Z{mode_list[0]}-Z{mode_list[-1]} (median sigma "
        f"{float(np.nanmedian(out_sigma[idx])):.3f} rad), two-photon signal x{result.gain:.2f} "
        f"with it corrected, {result.frames} two-photon frames")
    if curvature:
        result.profile = result.profile.with_two_photon_curvature(
            tuple(curvature), list(curvature.values()), bias_rad=curvature_bias_rad,
            frames=curvature_frames)
        missed = [j for j in curv_modes if j not in curvature]
        span = curvature_span(curvature)
        result.report.append(
            f"two-photon curvature: Z{curv_modes[0]}-Z{curv_modes[-1]} measured at the optimum "
            f"({curvature_frames} frames)"
            + (f", {span[0]:.2f}-{span[1]:.2f} x the simulator's typical" if span else "")
            + (f"; no maximum on {', '.join(f'Z{j}' for j in missed)} (the typical value "
               "is used)" if missed else ""))
    elif curv_modes:
        result.report.append(
            f"two-photon curvature: no mode of Z{curv_modes[0]}-Z{curv_modes[-1]} showed a "
            f"maximum ({curvature_frames} frames): the searches keep the typical values")
    return result
