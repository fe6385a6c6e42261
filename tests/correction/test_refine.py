"""Refinement: fitting the forward model to the stacks recovers the aberration a stack holds."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from napari_reflao.correction import Corrector, Refiner
from napari_reflao.optics import (
    CameraModel,
    ForwardModel,
    Imperfections,
    OpticalParams,
    Sample,
    parity_vector,
)
from napari_reflao.optics.spectra import sample_aberration

J = 15
PARAMS = OpticalParams(pupil_size_px=64, camera_size_px=96)
Z_UM = (-2.0, 0.0, 2.0)


def _stacks(fm: ForwardModel, sample: Sample, rng: np.random.Generator,
            exc: np.ndarray | None = None, det: np.ndarray | None = None) -> np.ndarray:
    from dataclasses import replace

    return np.stack([fm.stacks(exc, det, replace(sample, mirror_z_um=z), rng=rng)
                     for z in Z_UM])


def test_a_guide_star_fit_recovers_the_return_aberration_to_its_fisher_sigma() -> None:
    rng = np.random.default_rng(0)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    refiner = Refiner(PARAMS, Imperfections.typical(), J, window_px=64)
    truth = sample_aberration(1, "recipe", 1.5, J)
    det = sample_aberration(2, "smooth", 0.3, J)  # what the detection half displays
    stacks = _stacks(fm, Sample(reflector="point", det_rad=truth), rng, det=det)
    start = truth + np.r_[0.0, rng.normal(0.0, 0.15, J - 1)]  # a network's error
    out = refiner.refine(stacks, start, reflector="point", det_slm_rad=det, z_offsets_um=Z_UM)
    err = out.return_rad[1:] - truth[1:]
    assert np.sqrt(np.mean((start[1:] - truth[1:]) ** 2)) > 0.1
    assert np.sqrt(np.mean(err**2)) < 0.02
    assert out.stopped_by == "converged"
    assert out.reduced_chi2 == pytest.approx(1.0, abs=0.1)  # the model fits to the noise
    # the Fisher sigma is honest: the errors are of its size, not far below or above
    z = err / out.sigma_rad[1:]
    assert 0.3 < np.sqrt(np.mean(z**2)) < 3.0
    assert out.scale.shape == (3,) and np.all(out.pedestal > 0)


def test_the_fit_needs_the_dark_pedestal_and_finds_it() -> None:
    rng = np.random.default_rng(1)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    truth = sample_aberration(3, "tissue", 1.0, J)
    camera = CameraModel(background_counts=6.0)
    stacks = np.stack([fm.stacks(None, None, Sample(reflector="point", det_rad=truth,
                                                    mirror_z_um=z), camera=camera, rng=rng)
                       for z in Z_UM])
    out = Refiner(PARAMS, Imperfections.typical(), J, window_px=64).refine(
        stacks, np.zeros(J), reflector="point", z_offsets_um=Z_UM)
    assert out.pedestal == pytest.approx([6.0] * 3, abs=0.3)
    assert np.sqrt(np.mean((out.return_rad[1:] - truth[1:]) ** 2)) < 0.03


def test_on_a_mirror_the_fit_sees_the_twice_crossed_even_modes() -> None:
    rng = np.random.default_rng(2)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    s = sample_aberration(4, "recipe", 1.0, J)
    stacks = _stacks(fm, Sample(exc_rad=s, det_rad=s), rng)
    par = parity_vector(J)
    expected = par * s + s  # even modes doubled, odd modes cancelled
    start = expected + np.r_[0.0, rng.normal(0.0, 0.15, J - 1)]  # a network's guess
    out = Refiner(PARAMS, Imperfections.typical(), J, window_px=64).refine(
        stacks, start, reflector="mirror", z_offsets_um=Z_UM)
    assert np.abs(start[1:] - expected[1:]).max() > 0.2
    assert np.abs(out.return_rad[1:] - expected[1:]).max() < 0.05
    assert out.reduced_chi2 == pytest.approx(1.0, abs=0.1)


def test_refinement_in_the_corrector_beats_a_wrong_network() -> None:
    """A network 0.3 rad off per mode; the refined correction lands near the truth."""
    rng = np.random.default_rng(3)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    truth = sample_aberration(5, "concentrated", 1.5, J)
    bias = np.r_[0.0, rng.normal(0.0, 0.3, J - 1)]

    class Rig:
        exc_rad = np.zeros(J)
        det_rad = np.zeros(J)

        def display(self, exc, det):
            self.exc_rad = np.zeros(J) if exc is None else np.asarray(exc, float)
            self.det_rad = np.zeros(J) if det is None else np.asarray(det, float)

        def snap_stacks(self, z_um):
            sample = Sample(reflector="point", det_rad=truth)
            return _stacks(fm, sample, rng, self.exc_rad, self.det_rad)

    def network(stacks):
        return {"det": np.repeat((truth + bias)[None], len(stacks), axis=0)}

    refiner = Refiner(PARAMS, Imperfections.typical(), J, window_px=64)
    for refine, tolerance in ((False, 0.25), (refiner, 0.03)):
        rig = Rig()
        corr = Corrector(rig, network, mode="guide_star", outputs=("det",), n_modes=J,
                         refine=refine)
        est = corr.correct(list(Z_UM))
        residual = np.sqrt(np.mean((rig.exc_rad[1:] + truth[1:]) ** 2))
        if refine is False:
            assert residual > tolerance and est.refinement is None
        else:
            assert residual < tolerance
            assert est.refinement is not None and est.network_exc_rad is not None


def test_refiner_refuses_what_it_cannot_fit() -> None:
    with pytest.raises(ValueError, match="window_px"):
        Refiner(PARAMS, n_modes=J, window_px=63)
    with pytest.raises(ValueError, match="modes"):
        Refiner(PARAMS, n_modes=J, modes=[1, 2])
    refiner = Refiner(PARAMS, n_modes=J, window_px=64)
    with pytest.raises(ValueError, match="shape"):
        refiner.refine(np.zeros((3, 64, 64), np.uint8), np.zeros(J), reflector="point")
    with pytest.raises(ValueError, match="reflector"):
        refiner.refine(np.zeros((1, 3, 96, 96), np.uint8), np.zeros(J), reflector="bead")
    with pytest.raises(ValueError, match="n_modes"):
        Corrector(object(), lambda s: {}, refine=refiner, n_modes=28)  # type: ignore[arg-type]


def test_a_fit_far_from_the_noise_starts_again_and_keeps_the_best() -> None:
    """Started at the twin of the truth, the first fit ends in a wrong basin, far above the
    noise; the fit starts again and finds the truth."""
    rng = np.random.default_rng(6)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    truth = sample_aberration(7, "recipe", 2.0, J)
    stacks = _stacks(fm, Sample(reflector="point", det_rad=truth), rng)
    start = -truth  # the twin of the truth: as far off as a guess can be
    # 25 steps: the default 100 walk out of this basin unaided (slowly)
    once = Refiner(PARAMS, Imperfections.typical(), J, window_px=64, restart_chi2=None,
                   max_iterations=25).refine(stacks, start, reflector="point", z_offsets_um=Z_UM)
    again = Refiner(PARAMS, Imperfections.typical(), J, window_px=64, max_iterations=25).refine(
        stacks, start, reflector="point", z_offsets_um=Z_UM)
    assert once.starts == 1 and once.reduced_chi2 > 5.0
    assert again.starts == 4 and again.reduced_chi2 == pytest.approx(1.0, abs=0.1)
    assert np.sqrt(np.mean((again.return_rad[1:] - truth[1:]) ** 2)) < 0.02
    assert np.array_equal(again.start_rad, start)


def test_a_mode_far_off_is_found_by_the_scan_where_the_fit_s_local_steps_miss_it() -> None:
    """1.8 rad of spherical aberration on a mirror (3.6 rad of return phase) that the
    network's guess has not seen: Levenberg-Marquardt from the guess, and its restarts from the
    low orders and from flat, end far above the noise; the coordinate scan puts Z11 in the
    optimum's basin and the fit reaches the noise."""
    rng = np.random.default_rng(5)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    s = sample_aberration(5, "recipe", 0.3, J)
    s[10] += 1.8  # Z11
    stacks = _stacks(fm, Sample(exc_rad=s, det_rad=s), rng)
    expected = parity_vector(J) * s + s
    start = expected.copy()
    start[10] = 0.0  # the rest as a network would have it; the concentrated mode missed
    kw = {"reflector": "mirror", "z_offsets_um": Z_UM}
    blind = Refiner(PARAMS, Imperfections.typical(), J, window_px=64,
                    scan_span_rad=0.0).refine(stacks, start, **kw)
    scanned = Refiner(PARAMS, Imperfections.typical(), J, window_px=64).refine(
        stacks, start, **kw)
    assert blind.starts == 3 and blind.reduced_chi2 > 10.0
    assert abs(blind.return_rad[10] - expected[10]) > 1.0
    assert scanned.starts == 4 and scanned.reduced_chi2 == pytest.approx(1.0, abs=0.1)
    assert np.abs(scanned.return_rad[1:] - expected[1:]).max() < 0.02


def test_the_scan_s_reach_is_checked() -> None:
    for bad in (-1.0, float("nan"), 7.0):
        with pytest.raises(ValueError, match="scan_span_rad"):
            Refiner(PARAMS, n_modes=J, window_px=64, scan_span_rad=bad)


def test_refinement_is_a_setting_turned_on_and_off_with_its_refiner_kept() -> None:
    refiner = Refiner(PARAMS, n_modes=J, window_px=64)
    corr = Corrector(object(), lambda s: {}, n_modes=J, refine=refiner)  # type: ignore[arg-type]
    corr.use_refinement(False)
    assert corr.refiner is None
    corr.use_refinement(True)
    assert corr.refiner is refiner  # the same one: built once
    bare = Corrector(object(), lambda s: {}, n_modes=J)  # type: ignore[arg-type]
    bare.use_refinement(True)
    assert isinstance(bare.refiner, Refiner) and bare.refiner.n_modes == J


def test_a_fit_that_does_not_explain_the_stacks_leaves_the_network_estimate() -> None:
    """Stacks of a bead (an extended emitter the point model cannot describe): the fit ends far
    above the noise and the corrector keeps the network's estimate whole."""
    rng = np.random.default_rng(8)
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    truth = sample_aberration(9, "recipe", 1.0, J)
    sample = Sample(reflector="bead", det_rad=truth, bead_diameter_um=3.0)
    guess = truth + np.r_[0.0, rng.normal(0.0, 0.2, J - 1)]

    class Rig:
        exc_rad = np.zeros(J)
        det_rad = np.zeros(J)

        def display(self, exc, det):
            self.exc_rad = np.asarray(exc, float)
            self.det_rad = np.asarray(det, float)

        def snap_stacks(self, z_um):
            return _stacks(fm, sample, rng)

    corr = Corrector(Rig(), lambda s: {"det": np.repeat(guess[None], len(s), axis=0)},
                     mode="guide_star", outputs=("det",), n_modes=J,
                     refine=Refiner(PARAMS, Imperfections.typical(), J, window_px=64))
    est = corr.estimate(corr.acquire(list(Z_UM)))
    assert est.refinement is not None and est.refinement.reduced_chi2 > corr.refine_max_chi2
    assert np.allclose(est.exc_rad[1:], guess[1:])
