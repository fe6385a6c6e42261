"""The uncertainty gate: a mode whose sigma exceeds its estimate is left as the SLM shows it."""

import numpy as np
import pytest

from napari_reflao.correction import Corrector, Estimate
from napari_reflao.optics import parity_vector

J = 8


class SigmaScope:
    """A microscope whose 'network' reads the total aberration and reports a sigma per mode."""

    def __init__(self, sample, sigma, det_sigma=None):
        self.sample = np.asarray(sample, float)
        self.sigma = np.asarray(sigma, float)
        self.det_sigma = None if det_sigma is None else np.asarray(det_sigma, float)
        self.exc = np.zeros(J)
        self.det = np.zeros(J)

    @property
    def exc_rad(self):
        return self.exc.copy()

    @property
    def det_rad(self):
        return self.det.copy()

    def display(self, exc, det):
        self.exc = np.zeros(J) if exc is None else np.asarray(exc, float)
        self.det = np.zeros(J) if det is None else np.asarray(det, float)

    def snap_stack(self):
        stack = np.full((3, 16, 16), 2, np.uint8)
        stack[:, 8, 8] = 200
        return stack

    def snap_stacks(self, z):
        return np.stack([self.snap_stack() for _ in z])

    def predictor(self, stacks):
        k = len(stacks)
        total = np.tile(self.sample + self.exc, (k, 1))
        det_total = np.tile(self.sample + self.det, (k, 1))
        det_sigma = self.sigma if self.det_sigma is None else self.det_sigma
        return {"exc": total, "det": det_total,
                "exc_sigma": np.tile(self.sigma, (k, 1)), "det_sigma": np.tile(det_sigma, (k, 1))}


SAMPLE = np.array([0, 0.5, -0.4, 0.30, 0.05, -0.02, 0.6, 0.1])
SIGMA = np.array([0, 0.1, 0.1, 0.10, 0.10, 0.10, 0.1, 0.2])  # Z5, Z6, Z8: sigma > |estimate|


def test_a_mode_whose_sigma_exceeds_its_estimate_is_left_alone():
    scope = SigmaScope(SAMPLE, SIGMA)
    corr = Corrector(scope, scope.predictor, n_modes=J)
    est = corr.correct()
    np.testing.assert_allclose(est.exc_sigma_rad, SIGMA)
    assert corr.gated_modes(est)["exc"] == (5, 6, 8)
    assert corr.left_alone(est) == (5, 6, 8)
    applied = [1, 2, 3, 6]  # 0-based: Z2, Z3, Z4, Z7
    np.testing.assert_allclose(scope.exc[applied], -SAMPLE[applied])
    np.testing.assert_array_equal(scope.exc[[4, 5, 7]], 0.0)  # as the SLM showed them


def test_the_gate_is_off_with_none_and_scales_with_its_threshold():
    scope = SigmaScope(SAMPLE, SIGMA)
    corr = Corrector(scope, scope.predictor, n_modes=J, uncertainty_threshold=None)
    est = corr.correct()
    assert corr.gated_modes(est) == {"exc": (), "det": ()}
    np.testing.assert_allclose(scope.exc[1:], -SAMPLE[1:])
    # a lower threshold gates more: sigma > 0.3 |estimate| also gates Z4
    loose = Corrector(scope, scope.predictor, n_modes=J, uncertainty_threshold=0.3)
    assert loose.gated_modes(Estimate(SAMPLE, None, {}, SIGMA))["exc"] == (4, 5, 6, 8)
    with pytest.raises(ValueError, match="uncertainty_threshold"):
        Corrector(scope, scope.predictor, n_modes=J, uncertainty_threshold=-1)


def test_a_network_without_a_variance_head_applies_every_mode():
    scope = SigmaScope(SAMPLE, SIGMA)

    def no_sigma(stacks):
        out = scope.predictor(stacks)
        return {"exc": out["exc"], "det": out["det"]}

    corr = Corrector(scope, no_sigma, n_modes=J)
    est = corr.correct()
    assert est.exc_sigma_rad is None and est.det_sigma_rad is None
    assert corr.left_alone(est) == ()
    np.testing.assert_allclose(scope.exc[1:], -SAMPLE[1:])


def test_modes_outside_the_visible_set_and_gated_modes_are_reported_together():
    scope = SigmaScope(SAMPLE, SIGMA)
    corr = Corrector(scope, scope.predictor, n_modes=J, modes=(4, 5, 6))
    est = corr.correct()
    assert corr.left_alone(est) == (2, 3, 5, 6, 7, 8)
    np.testing.assert_allclose(scope.exc[3], -SAMPLE[3])
    np.testing.assert_array_equal(np.delete(scope.exc, 3), 0.0)


def test_the_detection_half_is_gated_by_its_own_sigma():
    det_sigma = np.array([0, 1.0, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01])  # only Z2 gated
    scope = SigmaScope(SAMPLE, SIGMA, det_sigma)
    corr = Corrector(scope, scope.predictor, n_modes=J)
    est = corr.estimate(corr.acquire())
    corr.apply(est, detection=True)
    assert corr.gated_modes(est)["det"] == (2,)
    assert scope.det[1] == 0.0
    np.testing.assert_allclose(scope.det[2:], -SAMPLE[2:])


def test_averaged_stacks_carry_the_mean_of_their_sigmas():
    scope = SigmaScope(SAMPLE, SIGMA)

    def varying(stacks):
        out = scope.predictor(stacks)
        out["exc_sigma"] = out["exc_sigma"] * np.arange(1, len(stacks) + 1)[:, None]
        return out

    corr = Corrector(scope, varying, n_modes=J)
    est = corr.estimate(corr.acquire([-2, 0, 2]))
    assert est.n_stacks == 3
    np.testing.assert_allclose(est.exc_sigma_rad, 2 * SIGMA)  # mean of 1x, 2x, 3x
    assert est.per_stack["exc_sigma"].shape == (3, J)


def test_guide_star_sigma_follows_the_mapping():
    scope = SigmaScope(SAMPLE, SIGMA)
    point = Corrector(scope, scope.predictor, n_modes=J, mode="guide_star")
    est = point.estimate(point.acquire())
    np.testing.assert_allclose(est.exc_sigma_rad, SIGMA)
    mirror = Corrector(scope, scope.predictor, n_modes=J, mode="guide_star", mapping="mirror")
    est = mirror.estimate(mirror.acquire())
    even = parity_vector(J) > 0
    np.testing.assert_allclose(est.exc_sigma_rad[even], SIGMA[even] / 2)
    np.testing.assert_array_equal(est.exc_sigma_rad[~even], 0.0)
    m = np.diag(parity_vector(J)).astype(float) * 2.0
    matrix = Corrector(scope, scope.predictor, n_modes=J, mode="guide_star", mapping="matrix",
                       matrix=m)
    est = matrix.estimate(matrix.acquire())
    np.testing.assert_allclose(est.exc_sigma_rad[1:], SIGMA[1:] / 2)


def test_revert_puts_back_the_estimate_whose_correction_is_displayed():
    scope = SigmaScope(SAMPLE, SIGMA)
    corr = Corrector(scope, scope.predictor, n_modes=J)
    assert corr.last_applied is None
    first = corr.correct()
    second = corr.correct()
    assert corr.last_applied is second
    corr.revert()  # the SLM shows the first correction again, and the record says so
    assert corr.last_applied is first
    np.testing.assert_allclose(corr.exc_rad, scope.exc)
    corr.reset()
    assert corr.last_applied is None
    corr.revert()
    assert corr.last_applied is first


def test_the_gate_counts_only_the_modes_an_update_could_change():
    from napari_reflao.correction import mask_estimate

    scope = SigmaScope(SAMPLE, SIGMA)
    est = Estimate(SAMPLE, None, {}, SIGMA)  # Z5, Z6, Z8 too uncertain
    limited = Corrector(scope, scope.predictor, n_modes=J, modes=(4, 5, 6))
    assert limited.gated_modes(est)["exc"] == (5, 6)  # Z8 is not limited's to change
    assert limited.left_alone(est) == (2, 3, 5, 6, 7, 8)
    # a mode masked out of an update carries no sigma: not counted as kept off by the gate
    corr = Corrector(scope, scope.predictor, n_modes=J)
    masked = mask_estimate(est, (2, 3, 4, 5))
    np.testing.assert_array_equal(masked.exc_sigma_rad, [0, 0.1, 0.1, 0.1, 0.1, 0, 0, 0])
    assert corr.gated_modes(masked)["exc"] == (5,)
