"""Sensorless searches that need fewer frames than ``2N + 1`` per round: a calibrated curvature.

The classical modal search (:func:`~napari_reflao.correction.modal_sensorless`) measures each
mode at ``+b`` and ``-b`` around the centre because it fits, per mode and per round, both the
optimum and the *curvature* of the metric. Near focus the metric of a thin fluorescent layer is
close to a Gaussian in each Zernike mode,

    ``log M(c) = log M* - sum_j k_j (c_j - a_j)^2``,

and its curvature ``k_j`` (per rad^2) is a property of the optics and the metric, not of the
sample: measured once (:func:`calibrate_curvature`), it leaves one unknown per mode, the
optimum ``a_j``. Then

- :func:`curvature_sensorless` (**N + 1**): per round the centre plus one biased measurement
  per mode; ``a_j - c_j = (Delta_j / k_j + delta^2) / (2 delta)`` with
  ``Delta_j = log M(c + delta e_j) - log M(c)`` (the bias sign alternates between rounds). By
  default one more probe per round (**N + 2**) re-measures the curvature's overall scale: far
  from the optimum a real focus's metric is flatter than the Gaussian calibrated near it;
- :func:`model_sensorless` (**model-based**): the same quadratic model fitted by least squares
  to *every* measurement made so far (unknowns: ``log M* - sum k a^2`` and the ``N`` optima),
  re-centred after each cycle of probes, so that no frame's information is thrown away.

Both accept a combined step only if the measured metric rose (else half of it, else nothing),
like the modal search, so a round never makes the focus worse by more than the noise of one
frame. ``docs/correction.md`` compares the three on the rig and says which the hybrid uses.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao.correction._sensorless import SensorlessResult, _mode_list, _start

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = ["CurvatureCalibration", "calibrate_curvature", "curvature_sensorless",
           "model_sensorless"]


@dataclass(frozen=True)
class CurvatureCalibration:
    """Curvature of ``log(metric)`` per mode, measured once.

    Attributes
    ----------
    modes
        Noll indices calibrated.
    curvature_per_rad2
        ``k_j`` of each mode (per rad^2; > 0 for a maximum), in the order of ``modes``.
    bias_rad
        Bias the calibration used (radians).
    measurements
        Frames it took (``2N + 1``).
    """

    modes: tuple[int, ...]
    curvature_per_rad2: tuple[float, ...]
    bias_rad: float
    measurements: int

    def vector(self, n_modes: int) -> np.ndarray:
        """``(J,)`` curvatures (per rad^2), NaN for modes not calibrated."""
        k = np.full(int(n_modes), np.nan)
        for j, v in zip(self.modes, self.curvature_per_rad2, strict=True):
            if j <= n_modes:
                k[j - 1] = v
        return k

    def to_dict(self) -> dict[str, object]:
        """Plain dict (JSON-ready)."""
        return {"modes": list(self.modes), "curvature_per_rad2": list(self.curvature_per_rad2),
                "bias_rad": self.bias_rad, "measurements": self.measurements}


def _distinct_modes(n_modes: int, modes: Sequence[int] | None) -> list[int]:
    """:func:`_mode_list`, each mode once (one unknown per mode in the fits below)."""
    out = _mode_list(n_modes, modes)
    if len(set(out)) != len(out):
        raise ValueError(f"modes must not repeat, got {out}")
    return out


def _check_positive(name: str, v: float) -> float:
    v = float(v)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v}")
    return v


def _bias_and_cap(bias_rad: float, max_step_rad: float | None) -> tuple[float, float]:
    """The checked probe bias and largest step per mode (default twice the bias), radians."""
    b = _check_positive("bias_rad", bias_rad)
    return b, (2 * b if max_step_rad is None else _check_positive("max_step_rad", max_step_rad))


class _Counter:
    """Counts calls of ``measure``, keeps a search's centres and times it, for its result.

    Refuses non-finite metrics; :meth:`log` floors non-positive ones.
    """

    def __init__(self, measure: Callable[[np.ndarray], float]) -> None:
        self.measure = measure
        self.count = 0
        self.floor = 0.0
        self.t0 = time.perf_counter()
        self.history: list[np.ndarray] = []
        self.metrics: list[float] = []

    def __call__(self, c: np.ndarray) -> float:
        self.count += 1
        v = float(self.measure(c.copy()))
        if not math.isfinite(v):
            raise ValueError(f"the metric returned {v}; it must be a finite number")
        return v

    def first(self, c: np.ndarray) -> float:
        """Measure and keep the starting point ``c``; the log's floor: a millionth of its metric."""
        v = self(c)
        self.floor = max(abs(v), 1e-12) * 1e-6
        self.keep(c, v)
        return v

    def keep(self, c: np.ndarray, metric: float) -> None:
        """Record the centre ``c`` (and its metric) after a round or cycle."""
        self.history.append(c.copy())
        self.metrics.append(metric)

    def result(self, c: np.ndarray, metric: float) -> SensorlessResult:
        """The search's result: correction ``c``, its metric, every frame counted."""
        return SensorlessResult(correction_rad=c, metric=metric, measurements=self.count,
                                history=np.array(self.history), metric_history=self.metrics,
                                elapsed_s=time.perf_counter() - self.t0)

    def log(self, v: float) -> float:
        return math.log(max(v, self.floor))


def calibrate_curvature(
    measure: Callable[[np.ndarray], float],
    n_modes: int = 28,
    modes: Sequence[int] | None = None,
    *,
    bias_rad: float = 0.7,
    start_rad: np.ndarray | None = None,
) -> CurvatureCalibration:
    """Measure the curvature of ``log(metric)`` per mode at a well-corrected state (``2N + 1``).

    Parameters
    ----------
    measure
        Displays an excitation correction (``(J,)`` radians) and returns the metric (> 0).
    n_modes
        Length ``J`` of the coefficient vectors.
    modes
        Noll indices to calibrate (default ``4 .. J``).
    bias_rad
        Bias ``b`` (radians): ``k_j = -(log M(+b) + log M(-b) - 2 log M(0)) / (2 b^2)``.
    start_rad
        The state to calibrate at (default zero): on a bench without aberration, or after a
        good correction. The curvature of a Gaussian metric does not depend on where the
        optimum lies; it falls where the rest of the aberration is large.

    Returns
    -------
    CurvatureCalibration
    """
    mode_list = _distinct_modes(n_modes, modes)
    b = _check_positive("bias_rad", bias_rad)
    c = _start(n_modes, start_rad)
    m = _Counter(measure)
    y0 = m(c)
    if y0 <= 0:
        raise ValueError(f"the metric at the calibration state is {y0}; it must be > 0")
    m.floor = y0 * 1e-6
    ks = []
    for j in mode_list:
        e = np.zeros(n_modes)
        e[j - 1] = b
        yp, ym = m.log(m(c + e)), m.log(m(c - e))
        ks.append(float(-(yp + ym - 2 * math.log(y0)) / (2 * b * b)))
    return CurvatureCalibration(tuple(mode_list), tuple(ks), b, m.count)


def _curvatures(calibration: CurvatureCalibration | np.ndarray, n_modes: int,
                mode_list: list[int]) -> np.ndarray:
    k = (calibration.vector(n_modes) if isinstance(calibration, CurvatureCalibration)
         else np.asarray(calibration, dtype=float))
    if k.shape != (n_modes,):
        raise ValueError(f"the curvature must be a ({n_modes},) vector or a CurvatureCalibration")
    missing = [j for j in mode_list if not (np.isfinite(k[j - 1]) and k[j - 1] > 0)]
    if missing:
        raise ValueError(f"no positive calibrated curvature for modes {missing}: calibrate them")
    return k


def _accept(m: _Counter, c: np.ndarray, centre: float, step: np.ndarray,
            budget: int | None, alone: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Keep ``c + step`` (or half of it, or ``c + alone``) only if the measured metric rose.

    ``alone`` is tried last, one more frame, only when both fractions of ``step`` were refused.
    """
    trials = [step, 0.5 * step] + ([] if alone is None else [alone])
    for s in trials:
        if budget is not None and m.count >= budget:
            break
        trial = m(c + s)
        if trial > centre:
            return c + s, trial
    return c, centre


def check_min_gain(min_gain: float | None) -> None:
    """Refuse a ``min_gain`` (fraction of the metric) that is not a finite number >= 0 or None."""
    if min_gain is not None and not (math.isfinite(min_gain) and min_gain >= 0):
        raise ValueError(f"min_gain must be a fraction >= 0 (e.g. 0.02) or None, got {min_gain}")


def curvature_sensorless(
    measure: Callable[[np.ndarray], float],
    curvature: CurvatureCalibration | np.ndarray,
    n_modes: int = 28,
    modes: Sequence[int] | None = None,
    *,
    bias_rad: float = 0.7,
    rounds: int = 3,
    start_rad: np.ndarray | None = None,
    max_step_rad: float | None = None,
    max_measurements: int | None = None,
    fit_scale: bool = True,
    min_gain: float | None = None,
) -> SensorlessResult:
    """Maximise the metric with ``N + 2`` (or ``N + 1``) frames a round and a calibrated curvature.

    Parameters
    ----------
    measure
        Displays an excitation correction (``(J,)`` radians) and returns the metric (> 0).
    curvature
        :func:`calibrate_curvature`'s result, or a ``(J,)`` vector of ``k_j`` (per rad^2).
    n_modes, modes
        As :func:`~napari_reflao.correction.modal_sensorless` (default modes ``4 .. J``).
    bias_rad
        Bias ``delta`` (radians): ``+delta`` in even rounds, ``-delta`` in odd ones.
    rounds
        Rounds of probes and one accept measurement (which is the next round's centre).
    start_rad
        Starting correction (default zero), e.g. a network's estimate.
    max_step_rad
        Largest step per mode and round (default ``2 * bias_rad``): beyond it the quadratic
        model is an extrapolation.
    max_measurements
        Frames to use at most. A round that no longer fits is shortened to the modes that
        moved most in the round before (at least 3 of them, with the curvature scale of that
        round); if not even that fits, the search ends.
    fit_scale
        Re-measure the curvature's overall scale each round with one extra probe (``-delta`` on
        the mode whose probe changed the metric most: ``N + 2`` frames per round). Far from the
        optimum the metric of a real focus is flatter than the Gaussian calibrated near it
        (by 2x at a two-photon signal of 0.2): a fixed curvature then under-steps. Measured on
        the rig: docs/correction.md.
    min_gain
        Stop after a round whose kept step raised the measured metric by less than this
        fraction (e.g. ``0.02``; a round whose step was refused counts as no gain): the frames
        of rounds that could only chase the noise are saved. ``None`` (default): all
        ``rounds``.

    Returns
    -------
    SensorlessResult
        ``measurements`` counts every frame, the accept checks included.
    """
    mode_list = _distinct_modes(n_modes, modes)
    k = _curvatures(curvature, n_modes, mode_list)
    b, cap = _bias_and_cap(bias_rad, max_step_rad)
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    check_min_gain(min_gain)
    c = _start(n_modes, start_rad)
    m = _Counter(measure)
    centre = m.first(c)
    scale = 1.0
    last_step = np.zeros(n_modes)
    for r in range(rounds):
        probe_modes = mode_list
        scale_probe = fit_scale
        if max_measurements is not None:
            left = max_measurements - m.count
            if left < len(mode_list) + 1 + int(fit_scale):  # the full round does not fit
                scale_probe = False
                fit = left - 1  # probes, leaving the accept measurement
                if r == 0 or fit < 3:
                    break
                ranked = sorted(mode_list, key=lambda j: -abs(last_step[j - 1]))
                probe_modes = sorted(ranked[:fit])
        delta = b if r % 2 == 0 else -b
        y0 = m.log(centre)
        diffs = {}
        for j in probe_modes:
            e = np.zeros(n_modes)
            e[j - 1] = delta
            diffs[j] = m.log(m(c + e)) - y0
        tail = None  # a mode whose three probes show no maximum
        if scale_probe:
            jm = max(probe_modes, key=lambda j: abs(diffs[j]))
            e = np.zeros(n_modes)
            e[jm - 1] = -delta
            opposite = m.log(m(c + e)) - y0
            measured = -(diffs[jm] + opposite) / (2 * delta * delta)
            # clipped: one noisy pair must not make the model absurd
            scale = float(np.clip(measured / k[jm - 1], 0.2, 1.5))
            if measured <= 0:
                # no maximum along jm within +/-delta: either every mode is far off (a flat
                # metric: the floor's long steps) or jm alone is, on the metric's heavy tail
                # (log(two-photon signal) is no parabola beyond ~1 rad). If the round's step
                # is refused, jm alone is tried, by the cap uphill
                tail = np.zeros(n_modes)
                tail[jm - 1] = cap * math.copysign(1.0, (diffs[jm] - opposite) * delta)
        step = np.zeros(n_modes)
        for j in probe_modes:
            x = (diffs[j] / (scale * k[j - 1]) + delta * delta) / (2 * delta)
            step[j - 1] = float(np.clip(x, -cap, cap))
        before = centre
        c, centre = _accept(m, c, centre, step, max_measurements, tail)
        last_step = step
        m.keep(c, centre)
        if min_gain is not None and centre < before * (1.0 + min_gain):
            break
    return m.result(c, centre)


def model_sensorless(
    measure: Callable[[np.ndarray], float],
    curvature: CurvatureCalibration | np.ndarray,
    n_modes: int = 28,
    modes: Sequence[int] | None = None,
    *,
    bias_rad: float = 0.7,
    max_measurements: int = 34,
    start_rad: np.ndarray | None = None,
    max_step_rad: float | None = None,
    trust_rad: float | None = None,
) -> SensorlessResult:
    """Fit the quadratic model of ``log(metric)`` to every measurement; probe around the fit.

    Unknowns: the ``N`` optima ``a_j`` and ``C = log M* - sum k_j a_j^2``; each measurement
    ``y_i = log M(c_i)`` is one linear equation
    ``y_i + sum_j k_j c_ij^2 = C + 2 sum_j k_j c_ij a_j``. A cycle probes the current centre
    ``+/- delta e_j`` for every mode (signs alternating between cycles), then solves the
    weighted least-squares fit of all measurements (weight ``exp(-|c_i - centre|^2 /
    (2 trust^2))``: the quadratic model holds near the optimum) and measures the fitted optimum,
    kept only if the metric rose (as :func:`curvature_sensorless`).

    Parameters
    ----------
    measure, curvature, n_modes, modes, bias_rad, start_rad, max_step_rad
        As :func:`curvature_sensorless`.
    max_measurements
        Frames to use in all (the first measurement included); the last cycle is cut short
        to end with the measurement of a fitted optimum.
    trust_rad
        Radius of the weighting (default ``3 * bias_rad``).

    Returns
    -------
    SensorlessResult
        ``history`` holds the centre after each cycle.
    """
    mode_list = _distinct_modes(n_modes, modes)
    k = _curvatures(curvature, n_modes, mode_list)
    b, cap = _bias_and_cap(bias_rad, max_step_rad)
    trust = 3 * b if trust_rad is None else _check_positive("trust_rad", trust_rad)
    n = len(mode_list)
    if max_measurements < 3:
        raise ValueError(f"max_measurements must be >= 3, got {max_measurements}")
    c = _start(n_modes, start_rad)
    m = _Counter(measure)
    centre = m.first(c)
    idx = np.array(mode_list) - 1
    kk = k[idx]
    points: list[np.ndarray] = [c[idx].copy()]
    values: list[float] = [m.log(centre)]
    cycle = 0
    while m.count < max_measurements:
        delta = b if cycle % 2 == 0 else -b
        # probes of this cycle, leaving one frame for the fitted optimum
        probes = min(n, max_measurements - m.count - 1)
        if probes < 1:
            break
        order = np.roll(np.arange(n), -cycle * probes % n)[:probes]
        for i in order:
            p = c.copy()
            p[idx[i]] += delta
            points.append(p[idx].copy())
            values.append(m.log(m(p)))
        a = np.array(points)
        y = np.array(values)
        w = np.exp(-np.sum((a - c[idx]) ** 2, axis=1) / (2 * trust**2))
        design = np.column_stack([np.ones(len(y)), 2 * a * kk])
        rhs = y + a**2 @ kk
        sw = np.sqrt(w)
        sol = np.linalg.lstsq(design * sw[:, None], rhs * sw, rcond=None)[0]
        step = np.zeros(n_modes)
        step[idx] = np.clip(sol[1:] - c[idx], -cap, cap)
        trial_c = c + step
        trial = m(trial_c)
        points.append(trial_c[idx].copy())
        values.append(m.log(trial))
        if trial > centre:
            c, centre = trial_c, trial
        m.keep(c, centre)
        cycle += 1
    return m.result(c, centre)
