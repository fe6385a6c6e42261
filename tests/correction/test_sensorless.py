import numpy as np
import pytest

from napari_reflao.correction import modal_sensorless
from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample
from napari_reflao.optics.metrics import two_photon_signal

J = 11


def test_gaussian_metric_is_corrected_in_one_round_with_2n_plus_1_measurements():
    truth = np.zeros(J)
    truth[[3, 5, 10]] = [0.7, -0.4, 0.3]
    res = modal_sensorless(lambda c: np.exp(-np.sum((c + truth) ** 2)), J, rounds=1)
    n = J - 3  # modes 4..J
    assert res.measurements == 2 * n + 1 + 1  # one round plus the final check
    assert np.allclose(res.correction_rad, -truth, atol=1e-9)
    assert res.metric == pytest.approx(1.0)


def test_sensorless_ao_raises_the_two_photon_signal_through_a_sample_aberration():
    params = OpticalParams(pupil_size_px=64, camera_size_px=64)
    model = ForwardModel(params, Imperfections.none(), J)
    layer = np.zeros(J)
    layer[[3, 4, 10]] = [0.6, -0.5, 0.4]  # even modes: defocus, astigmatism, spherical
    sample = Sample(exc_rad=layer)

    def measure(c):
        return float(two_photon_signal(model, c, sample))

    before = measure(np.zeros(J))
    res = modal_sensorless(measure, J, bias_rad=0.5, rounds=2)
    assert before < 0.6
    assert res.metric > 0.95
    assert res.metric_history == sorted(res.metric_history)  # each round helps


def test_a_combined_step_that_does_not_help_is_halved_then_refused():
    # two modes that act on the metric together: each parabola asks for the whole offset, so
    # the combined step overshoots to the mirror point (no better); half of it is exact
    def metric(c):
        return float(np.exp(-((c[3] + c[4] - 1.0) ** 2)))

    res = modal_sensorless(metric, 5, modes=[4, 5], rounds=1, bias_rad=1.0)
    assert res.measurements == 1 + 4 + 2  # centre, 2 per mode, full step, half step
    np.testing.assert_allclose(res.correction_rad[3:], [0.5, 0.5], atol=1e-9)
    assert res.metric == pytest.approx(1.0)
    # a metric that no step can raise: the correction stays where it started
    flat = modal_sensorless(lambda c: 1.0 - 1e-3 * np.sum(c**2), 5, rounds=2)
    np.testing.assert_array_equal(flat.correction_rad, np.zeros(5))
    assert flat.metric_history == [1.0, 1.0, 1.0]


def test_steps_stay_within_the_measured_interval():
    # the optimum is 3 rad away: one round moves one bias (1 rad), never further
    res = modal_sensorless(lambda c: float(np.exp(-0.1 * (c[3] - 3.0) ** 2)), 5, modes=[4],
                           rounds=1, bias_rad=1.0)
    assert res.correction_rad[3] == pytest.approx(1.0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="modes must be Noll indices"):
        modal_sensorless(lambda c: 1.0, J, modes=[1])
    with pytest.raises(ValueError, match="bias_rad"):
        modal_sensorless(lambda c: 1.0, J, bias_rad=0)
    with pytest.raises(ValueError, match="finite"):
        modal_sensorless(lambda c: float("nan"), J)
