"""Classical modal sensorless adaptive optics: the baseline, and a fallback without reflection.

For each round, with the current excitation correction ``c`` and a bias ``b`` (radians), the
metric (e.g. the two-photon signal) is measured once at ``c`` and at ``c +/- b e_j`` for each
corrected mode ``j``: ``2N + 1`` measurements for ``N`` modes. Each mode's optimum is the vertex of
the parabola through its three measurements; for a Gaussian-shaped metric (two-photon signal,
Strehl ratio) the parabola is fitted to the logarithm of the metric, which is exact for
``M(a) = M0 exp(-k (a - a0)^2)`` (Booth et al.). All modes are updated together at the end of a
round, which is what makes ``2N + 1`` enough; it assumes the modes act independently on the
metric, which holds for small aberrations and fails for large ones. So that a round can never
make things worse:

- a mode's step is clipped to the measured interval ``+/- b`` (a vertex outside it is an
  extrapolation), and a mode whose three measurements show no maximum moves to the best of them;
- the combined step is measured (that measurement is the next round's centre) and kept only if
  the metric rose; otherwise half the step is tried, and if that is not better either the round
  changes nothing (one or two extra measurements, counted).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = ["SensorlessResult", "modal_sensorless"]


@dataclass
class SensorlessResult:
    """Outcome of :func:`modal_sensorless`.

    Attributes
    ----------
    correction_rad
        Final excitation SLM coefficients (radians, ``(J,)``): display these.
    metric
        Metric measured at the final correction.
    measurements
        Number of metric measurements (frames) used.
    history
        Correction after each round, ``(rounds + 1, J)`` (the first row is the start).
    metric_history
        Metric at the start and after each round (non-decreasing).
    elapsed_s
        Wall time.
    """

    correction_rad: np.ndarray
    metric: float
    measurements: int
    history: np.ndarray
    metric_history: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0


def _mode_list(n_modes: int, modes: Sequence[int] | None) -> list[int]:
    """The Noll indices to correct (default ``Z_4 .. Z_J``), checked against ``J = n_modes``."""
    if not (isinstance(n_modes, int) and n_modes >= 2):
        raise ValueError(f"n_modes must be an integer >= 2, got {n_modes!r}")
    out = list(range(4, n_modes + 1)) if modes is None else [int(j) for j in modes]
    if not out:
        raise ValueError("modes is empty: name at least one Noll index to correct")
    bad = [j for j in out if not 2 <= j <= n_modes]
    if bad:
        raise ValueError(f"modes must be Noll indices in 2..{n_modes}, got {bad}")
    return out


def _start(n_modes: int, start_rad: np.ndarray | None) -> np.ndarray:
    """The starting coefficients ``(J,)`` (radians; default zeros), a checked copy."""
    c = np.zeros(n_modes) if start_rad is None else np.array(start_rad, dtype=float)
    if c.shape != (n_modes,) or not np.all(np.isfinite(c)):
        raise ValueError(f"start_rad must be a finite ({n_modes},) vector")
    return c


def _log_metric(v: float, floor: float) -> float:
    return math.log(max(v, floor))


def modal_sensorless(
    measure: Callable[[np.ndarray], float],
    n_modes: int = 28,
    modes: Sequence[int] | None = None,
    *,
    bias_rad: float = 1.0,
    rounds: int = 2,
    start_rad: np.ndarray | None = None,
    log_metric: bool = True,
) -> SensorlessResult:
    """Maximise a scalar image metric over Zernike modes with ``2N + 1`` measurements per round.

    Parameters
    ----------
    measure
        Displays an excitation correction (``(J,)`` coefficients, radians) and returns the
        metric (larger is better, > 0), e.g. the two-photon signal.
    n_modes
        Length ``J`` of coefficient vectors (Noll ``Z_1 .. Z_J``).
    modes
        Noll indices to correct; default ``4 .. J`` (piston and tip/tilt do not change the
        two-photon signal of a plane).
    bias_rad
        Bias amplitude ``b`` in radians; about the expected aberration per mode.
    rounds
        Number of rounds of ``2N + 1`` measurements.
    start_rad
        Starting correction (default zero).
    log_metric
        Fit parabolas to ``log(metric)`` (exact for Gaussian-shaped metrics).

    Returns
    -------
    SensorlessResult
    """
    mode_list = _mode_list(n_modes, modes)
    if not (math.isfinite(bias_rad) and bias_rad > 0):
        raise ValueError(f"bias_rad must be a finite number > 0, got {bias_rad}")
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    c = _start(n_modes, start_rad)
    t0 = time.perf_counter()
    count = 0

    def m(coeffs: np.ndarray) -> float:
        nonlocal count
        count += 1
        v = float(measure(coeffs))
        if not math.isfinite(v):
            raise ValueError(f"the metric returned {v}; it must be a finite number")
        return v

    history = [c.copy()]
    centre = m(c)
    metrics: list[float] = [centre]
    for _ in range(rounds):
        floor = max(abs(centre), 1e-12) * 1e-6
        step = np.zeros(n_modes)
        for j in mode_list:
            e = np.zeros(n_modes)
            e[j - 1] = bias_rad
            plus, minus = m(c + e), m(c - e)
            if log_metric:
                y0, yp, ym = (_log_metric(v, floor) for v in (centre, plus, minus))
            else:
                y0, yp, ym = centre, plus, minus
            curvature = yp + ym - 2 * y0
            if curvature < 0:  # a maximum: vertex of the parabola, within the measured interval
                a = float(np.clip(bias_rad * (ym - yp) / (2 * curvature), -bias_rad, bias_rad))
            else:  # no maximum: the best of the three measurements
                a = (0.0, bias_rad, -bias_rad)[int(np.argmax([y0, yp, ym]))]
            step[j - 1] = a
        for fraction in (1.0, 0.5):  # accept the combined step only if the metric rose
            trial = m(c + fraction * step)
            if trial > centre:
                c, centre = c + fraction * step, trial
                break
        history.append(c.copy())
        metrics.append(centre)
    final = centre
    return SensorlessResult(
        correction_rad=c,
        metric=final,
        measurements=count,
        history=np.array(history),
        metric_history=metrics,
        elapsed_s=time.perf_counter() - t0,
    )
