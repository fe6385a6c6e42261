"""Sensorless searches with a calibrated curvature: N + 1 per round, and the model-based fit."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.correction import (
    CurvatureCalibration,
    calibrate_curvature,
    curvature_sensorless,
    model_sensorless,
)
from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample
from napari_reflao.optics.metrics import two_photon_signal

J = 11
MODES = [4, 5, 7, 8, 11]
K = np.zeros(J)
K[np.array(MODES) - 1] = [1.8, 1.4, 1.7, 1.7, 2.0]  # per rad^2


def gaussian(optimum: np.ndarray, k: np.ndarray = K):
    """An exactly Gaussian metric ``exp(-sum k_j (c_j - a_j)^2)``."""
    def measure(c: np.ndarray) -> float:
        return float(np.exp(-np.sum(k * (c - optimum) ** 2)))
    return measure


def optimum() -> np.ndarray:
    a = np.zeros(J)
    a[np.array(MODES) - 1] = [0.5, -0.3, 0.8, -0.6, 0.2]
    return a


def test_the_calibration_recovers_the_curvature_of_a_gaussian_metric_in_2n_plus_1() -> None:
    cal = calibrate_curvature(gaussian(optimum()), J, MODES, bias_rad=0.7)
    assert cal.measurements == 2 * len(MODES) + 1
    np.testing.assert_allclose(cal.curvature_per_rad2, K[np.array(MODES) - 1], rtol=1e-9)
    assert np.isnan(cal.vector(J)[0]) and cal.vector(J)[3] == pytest.approx(1.8)


def test_n_plus_1_finds_the_optimum_of_a_gaussian_in_one_round() -> None:
    res = curvature_sensorless(gaussian(optimum()), K, J, MODES, bias_rad=0.7, rounds=1,
                               fit_scale=False)
    assert res.measurements == len(MODES) + 2  # centre, one probe per mode, the accept check
    np.testing.assert_allclose(res.correction_rad, optimum(), atol=1e-9)
    assert res.metric == pytest.approx(1.0)


def test_one_scale_probe_a_round_repairs_a_curvature_calibrated_20_percent_wrong() -> None:
    wrong = K * 1.2
    res = curvature_sensorless(gaussian(optimum()), wrong, J, MODES, bias_rad=0.7, rounds=1)
    assert res.measurements == len(MODES) + 3  # and the probe at -delta of the steepest mode
    np.testing.assert_allclose(res.correction_rad, optimum(), atol=1e-9)
    fixed = curvature_sensorless(gaussian(optimum()), wrong, J, MODES, bias_rad=0.7, rounds=1,
                                 fit_scale=False)
    assert np.abs(fixed.correction_rad - optimum()).max() > 0.02


def heavy_tailed(optimum: np.ndarray, tailed: int, k: np.ndarray = K):
    """Gaussian in every mode but ``tailed``, ``1 / (1 + k u^2 / 2)^2`` in that one.

    The two-photon signal of a focus falls like that for one strong mode: its log has the
    Gaussian's curvature ``-k`` at the optimum and turns convex beyond ~1 rad, where no parabola
    through three probes peaks.
    """
    j = tailed - 1

    def measure(c: np.ndarray) -> float:
        u = c - optimum
        rest = np.sum(np.delete(k * u**2, j))
        return float(np.exp(-rest) / (1.0 + k[j] * u[j] ** 2 / 2) ** 2)
    return measure


def test_a_mode_on_the_metrics_tail_steps_uphill_without_rescaling_the_others() -> None:
    # one coma 1.5 rad off, the rest within 0.2: at +/-0.7 rad the coma's probes rise
    # monotonically (no maximum); the scale made from them (clipped to 0.2) makes every other
    # mode step five times too far (Z5 and Z11 by the cap, 1.4 rad, the wrong way): the step is
    # refused whole and halved, and the coma alone is tried
    a = np.zeros(J)
    a[np.array(MODES) - 1] = [0.1, -0.1, 1.5, 0.2, 0.0]
    measure = heavy_tailed(a, 7)
    start = measure(np.zeros(J))
    res = curvature_sensorless(measure, K, J, MODES, bias_rad=0.7, rounds=1)
    assert res.correction_rad[6] == pytest.approx(1.4)  # the cap, uphill
    others = [j - 1 for j in MODES if j != 7]
    assert np.all(res.correction_rad[others] == 0.0)
    assert res.measurements == len(MODES) + 3 + 2  # the round, then two refused trials
    assert res.metric > 5 * start
    more = curvature_sensorless(measure, K, J, MODES, bias_rad=0.7, rounds=4)
    assert np.abs(more.correction_rad - a).max() < 0.05
    # from the other side, and with the bias of an odd round (-delta), it goes the other way
    b = a.copy()
    b[6] = -1.5
    back = curvature_sensorless(heavy_tailed(b, 7), K, J, MODES, bias_rad=0.7, rounds=1)
    assert back.correction_rad[6] == pytest.approx(-1.4)


def test_the_model_based_fit_finds_it_with_n_plus_2_frames() -> None:
    res = model_sensorless(gaussian(optimum()), K, J, MODES, bias_rad=0.7,
                           max_measurements=len(MODES) + 2)
    assert res.measurements == len(MODES) + 2
    np.testing.assert_allclose(res.correction_rad, optimum(), atol=1e-9)


def test_a_curvature_off_by_20_percent_converges_over_rounds_without_the_probe() -> None:
    wrong = K * 1.2
    res = curvature_sensorless(gaussian(optimum()), wrong, J, MODES, bias_rad=0.7, rounds=4,
                               fit_scale=False)
    err = np.abs(res.correction_rad - optimum()).max()
    assert err < 0.02
    assert np.all(np.diff(res.metric_history) >= 0)  # a round never lowers the metric


@pytest.mark.parametrize("search", [curvature_sensorless, model_sensorless])
def test_a_noisy_metric_never_ends_below_its_start_and_the_budget_holds(search) -> None:
    rng = np.random.default_rng(3)
    clean = gaussian(optimum())

    def noisy(c: np.ndarray) -> float:
        return clean(c) * (1 + 0.02 * rng.normal())

    kw = {"rounds": 3} if search is curvature_sensorless else {}
    res = search(noisy, K, J, MODES, bias_rad=0.7, max_measurements=20, **kw)
    assert res.measurements <= 20
    assert clean(res.correction_rad) > clean(np.zeros(J))
    assert res.metric_history[-1] >= res.metric_history[0]


def test_missing_or_non_positive_curvatures_are_refused_by_name() -> None:
    k = K.copy()
    k[6] = np.nan
    with pytest.raises(ValueError, match=r"modes \[7\]"):
        curvature_sensorless(gaussian(optimum()), k, J, MODES)
    cal = CurvatureCalibration((4, 5), (1.0, -0.2), 0.7, 5)
    with pytest.raises(ValueError, match=r"modes \[5\]"):
        model_sensorless(gaussian(optimum()), cal, J, [4, 5])
    with pytest.raises(ValueError, match="must not repeat"):
        curvature_sensorless(gaussian(optimum()), K, J, [4, 4])


def test_n_plus_1_raises_the_two_photon_signal_of_a_real_focus() -> None:
    # the two-photon signal of a plane is not exactly Gaussian: rounds converge anyway
    params = OpticalParams(pupil_size_px=64, camera_size_px=64)
    model = ForwardModel(params, Imperfections.none(), J)
    layer = np.zeros(J)
    layer[[6, 7, 9]] = [0.6, -0.5, 0.4]  # coma and trefoil: what a mirror hides
    sample = Sample(exc_rad=layer)

    def measure(c: np.ndarray) -> float:
        return float(two_photon_signal(model, c, sample))

    cal = calibrate_curvature(lambda c: float(two_photon_signal(model, c)), J, [7, 8, 9, 10])
    res = curvature_sensorless(measure, cal, J, [7, 8, 9, 10], bias_rad=0.7, rounds=3)
    assert measure(np.zeros(J)) < 0.5
    assert res.metric > 0.97
    assert res.measurements <= 1 + 3 * 6 + 3


def test_min_gain_ends_the_search_when_a_round_only_chases_the_noise() -> None:
    # a Gaussian found in one round: the second round cannot raise it, so it is the last
    full = curvature_sensorless(gaussian(optimum()), K, J, MODES, bias_rad=0.7, rounds=4,
                                fit_scale=False)
    thrifty = curvature_sensorless(gaussian(optimum()), K, J, MODES, bias_rad=0.7, rounds=4,
                                   fit_scale=False, min_gain=0.02)
    per_round = len(MODES) + 1  # probes and the accept check (+1 when a step is halved)
    assert thrifty.measurements <= 1 + 2 * (per_round + 1) < full.measurements
    np.testing.assert_allclose(thrifty.correction_rad, optimum(), atol=1e-9)
    # far from the optimum every round gains more than 2 %: all rounds run
    start = optimum() + np.where(K > 0, 0.9, 0.0)
    far = curvature_sensorless(gaussian(optimum(), 0.25 * K), 0.25 * K, J, MODES,
                               bias_rad=0.7, rounds=2, fit_scale=False, start_rad=start,
                               min_gain=0.02)
    assert len(far.metric_history) == 3 and far.metric_history[2] > far.metric_history[0]
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="min_gain"):
            curvature_sensorless(gaussian(optimum()), K, J, MODES, min_gain=bad)
