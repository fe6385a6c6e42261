"""The excitation beam's own aberration: measured once per rig by the two-photon search.

What a mirror returns carries ``(-1)^m exc + det`` of each path's static aberration, a guide
star only the detection path's; neither says what the *excitation* beam brings to the focus on
its own (the laser, the optics before the SLM, the objective). On most rigs that is the
largest part of what the correction leaves (0.4-0.6 rad RMS on rigs drawn around typical:
a two-photon signal of 0.65-0.75 with a flat SLM, docs/benchmarks.md). The two-photon signal
sees it directly: on a calibration sample without aberration of its own (fluorescent beads on
the mirror at the focus, or a thin fluorescent film), modal sensorless search over the static
modes finds the correction that cancels it; the profile records its negative as
``exc_static_rad`` (with a one-sigma uncertainty per mode from the last round's parabolas and
repeated frames), keeping what a mirror sees unchanged, and every correction then shows it
beneath its own pattern (:meth:`napari_reflao.acquisition.Microscope.use_rig`).

At that optimum the same beads then give the rig's **curvature of the two-photon signal** per
mode (:func:`~napari_reflao.correction.calibrate_curvature`, ``2N + 1`` frames), which the
curvature searches need: a Gaussian beam on the SLM or a shifted, scaled half make it 0.6-1.2x
the simulator's typical values, and a search with the wrong curvature steps short or long
(docs/benchmarks.md). The profile records it (:attr:`RigProfile.two_photon_curvature`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.correction._gate import DEFAULT_BOUNDS, CorrectionBounds
from napari_reflao.correction._hybrid import curvature_span
from napari_reflao.correction._sensorless import modal_sensorless
from napari_reflao.correction._twophoton import TwoPhotonSignal
from napari_reflao.optics import RigProfile
from napari_reflao.optics.profile import STATIC_MODES

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = ["ExcitationCalibration", "calibrate_excitation", "excitation_min_frames",
           "measure_curvature"]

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
        The measured aberration and its one-sigma uncertainty, ``(J,)`` radians (zeros / NaN
        outside ``modes``).
    modes
        The Noll indices searched.
    correction_rad
        What the search found on top of the start profile's system correction, ``(J,)``
        radians.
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
        res = modal_sensorless(signal, n, list(mode_list), bias_rad=bias_rad, rounds=int(rounds))
        if progress is not None:
            gain = res.metric / res.metric_history[0]
            progress(f"search: {res.measurements} frames, signal x{gain:.2f}")
        # the measured last round: the noise from repeats, each mode's vertex and its sigma
        c = res.correction_rad.copy()
        repeats = [signal(c) for _ in range(REPEATS)]
        logs = np.log(np.maximum(repeats, 1e-12))
        y0 = float(np.mean(logs))
        sigma_y = float(np.std(logs, ddof=1)) if REPEATS > 1 else 0.0
        b = bias_rad / 2
        step = np.zeros(n)
        sigma = np.full(n, np.nan)
        for j in mode_list:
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
    measured = np.zeros(n)
    before_static = np.asarray(start.imperfections.exc_static_rad, dtype=float)
    measured[: before_static.size] = before_static
    measured[idx] = measured[idx] - c[idx]  # the correction cancels it: static = old - found
    out_sigma = np.full(n, np.nan)
    out_sigma[idx] = sigma[idx]
    result = ExcitationCalibration(
        profile=start, exc_static_rad=measured, sigma_rad=out_sigma, modes=mode_list,
        correction_rad=c, signal_before=float(res.metric_history[0]), signal_after=float(final),
        frames=int(signal.measurements), rig_time_s=rig_s,
        elapsed_s=time.perf_counter() - t0, curvature=curvature or None,
        curvature_frames=curvature_frames)
    result.profile = start.with_excitation_static(measured, out_sigma, modes=mode_list,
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
