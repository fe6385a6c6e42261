"""The excitation beam's own aberration: measured by the two-photon search, cancelled at the SLM.

Issue 26: a mirror sees only ``(-1)^m exc + det`` of the paths' static aberrations and a guide
star only the detection path's, so the excitation's part is measured on the two-photon signal
of beads on the mirror and shown beneath every pattern (``Microscope.use_rig``). The rigs here
have their own seeds and were never used for tuning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_reflao.acquisition import from_config
from napari_reflao.correction import (
    Corrector,
    DarkFrameError,
    calibrate_excitation,
    excitation_min_frames,
)
from napari_reflao.optics import ForwardModel, Imperfections, RigProfile, draw_rig
from napari_reflao.truth import BenchTruth

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
MODES = tuple(range(5, 16))


def _exc_static_rig(seed: int, rms_rad: float = 0.5) -> RigProfile:
    """The typical rig with an excitation static aberration of ``rms_rad`` over Z5..Z15."""
    gen = np.random.default_rng(seed)
    c = gen.normal(size=len(MODES))
    c *= rms_rad / np.sqrt(np.sum(c**2))
    return RigProfile.typical().with_values(
        {f"exc_static_rad[Z{j}]": float(v) for j, v in zip(MODES, c, strict=True)})


def _padded(c: np.ndarray, n: int = 28) -> np.ndarray:
    out = np.zeros(n)
    out[: min(n, c.size)] = c[:n]
    return out


@pytest.fixture
def beads_on_mirror(tmp_path):
    """The simulated rig with beads on a clean mirror at the focus; its truth set per test."""
    mic = from_config(SIM_CFG)
    core, bench = mic.core, mic.bench
    core.setProperty(bench, "Reflector", "Beads on mirror")
    core.setProperty(bench, "AberrationRMS_rad", 0.0)
    core.setProperty(bench, "MirrorZ_um", 0.0)

    def use(truth: RigProfile) -> BenchTruth:
        path = truth.save(tmp_path / "truth.rig.json")
        core.setProperty(bench, "RigProfile", str(path))
        from napari_reflao.devices import bench_of

        return BenchTruth(bench_of(core))

    yield mic, use
    mic.close()


def test_the_search_measures_the_excitation_aberration_and_its_system_correction_cancels_it(
        beads_on_mirror):
    mic, use = beads_on_mirror
    truth_rig = _exc_static_rig(7101)
    truth = use(truth_rig)
    true_static = _padded(np.asarray(truth_rig.imperfections.exc_static_rad))
    cancel = _padded(truth_rig.system_correction_rad)  # through the half's true registration
    flat = truth(None).two_photon
    best = truth(cancel).two_photon  # the rig's own aberration cancelled
    assert flat < 0.85 < 0.97 < best  # 0.5 rad RMS costs a sixth of the signal
    assert truth(-true_static).two_photon < best - 0.002  # its negative is not the pattern
    shown = np.zeros(28)
    shown[4] = 0.2
    mic.display(shown, None)
    counts = mic.counts
    out = calibrate_excitation(mic, RigProfile.typical())
    # the SLM shows what it showed before: the record, and no system correction
    np.testing.assert_array_equal(mic.exc_rad, shown)
    assert not mic.system_exc_rad.any()
    # every two-photon frame counted, within the documented budget
    taken = mic.counts - counts
    assert taken.two_photon_frames == out.frames <= excitation_min_frames(len(MODES),
                                                                          n_curvature_modes=25)
    assert out.curvature_frames == 2 * 25 + 1
    assert out.rig_time_s > 0
    # what was measured is the aberration in the pupil's frame (to a few hundredths of a
    # radian RMS), its sigma the photon noise and the search's own error together ...
    err = (out.exc_static_rad - true_static)[4:15]
    assert np.sqrt(np.sum(err**2)) < 0.05
    sigma, photon = out.sigma_rad[4:15], out.photon_sigma_rad[4:15]
    assert np.all(np.isfinite(sigma)) and np.all(sigma >= photon) and np.all(photon > 0)
    assert out.replay is not None and out.replay.errors_rad.shape == (8, 28)
    assert np.sqrt(np.mean((err / sigma) ** 2)) < 2.0  # the errors are of the sigmas' size
    assert out.profile.fit["excitation"]["replay"]["replays"] == 8
    # ... and the profile shows the pattern found, moved by the replays' offset, beneath a
    # flat pattern: the signal restored
    mic.use_rig(out.profile)
    offset = RigProfile.typical().excitation_map(MODES) @ out.replay.bias_rad[4:15]
    np.testing.assert_allclose(mic.system_exc_rad[4:15], out.correction_rad[4:15] + offset,
                               atol=1e-12)
    assert 0 < np.sqrt(np.sum(offset**2)) < 0.05
    after = truth(mic.system_exc_rad).two_photon
    assert after > best - 0.02
    assert out.signal_after > out.signal_before
    assert out.profile.fit["excitation"]["frames"] == out.frames


def test_on_drawn_rigs_the_stated_sigma_covers_the_errors_of_the_excitation_aberration(
        beads_on_mirror):
    """Six rigs drawn at random (own seeds), each searched from its profile less the aberration.

    The truth is the simulator's ``exc_static_rad`` (the pupil's frame). With the last round's
    photon noise alone as sigma, and the SLM pattern's negative as the value, 15-36 % of the
    errors fell within one sigma on the benchmark's rigs.
    """
    from dataclasses import replace

    mic, use = beads_on_mirror
    z, photon_z = [], []
    for seed in range(7110, 7116):
        truth_rig = draw_rig(seed)
        use(truth_rig)
        start = replace(truth_rig, imperfections=replace(truth_rig.imperfections,
                                                         exc_static_rad=()))
        out = calibrate_excitation(mic, start, curvature_modes=None)
        err = (out.exc_static_rad - _padded(np.asarray(truth_rig.imperfections.exc_static_rad)))
        z += list(err[4:15] / out.sigma_rad[4:15])
        photon_z += list(err[4:15] / out.photon_sigma_rad[4:15])
    z, photon_z = np.abs(np.array(z)), np.abs(np.array(photon_z))
    assert 0.5 <= np.mean(z < 1) and 0.8 <= np.mean(z < 2)  # 66 modes: about 68 % / 95 %
    assert np.mean(photon_z < 1) < np.mean(z < 1)  # the photon noise alone claims too much


def test_the_replayed_search_finds_an_aligned_rigs_aberration_and_its_scatter_follows_the_noise():
    """The replays' error: none without noise on an aligned half, in proportion to the noise."""
    from napari_reflao.correction import replay_excitation_search
    from napari_reflao.optics import Imperfections, OpticalParams

    gen = np.random.default_rng(7106)
    e = np.zeros(15)
    e[4:15] = gen.normal(size=11) * 0.15 / np.sqrt(11)
    aligned = RigProfile(OpticalParams(), Imperfections(exc_static_rad=tuple(e)))
    quiet = replay_excitation_search(aligned, np.zeros(15), MODES, noise=0.0, replays=2)
    assert np.abs(quiet.errors_rad).max() < 5e-3  # two rounds and the last one: found
    assert quiet.evaluations <= 2 * excitation_min_frames(len(MODES), n_curvature_modes=0)
    spreads = [replay_excitation_search(aligned, np.zeros(15), MODES, noise=noise, replays=12,
                                        seed=3).scatter_rad[4:15] for noise in (0.01, 0.02)]
    ratio = np.sqrt(np.sum(spreads[1] ** 2) / np.sum(spreads[0] ** 2))
    assert 1.5 < ratio < 2.7  # one frame's noise, doubled: the search's scatter about doubles
    with pytest.raises(ValueError, match="replays"):
        replay_excitation_search(aligned, np.zeros(15), MODES, replays=1)


def test_the_curvature_is_measured_at_the_rigs_optimum_and_a_gaussian_beam_lowers_it(
        beads_on_mirror):
    """A Gaussian beam on the SLM weights the pupil's centre: the outer modes matter less.

    The curvature the calibration measures on the beads (shot noise and all) equals the noise-
    free curvature of the true bench at its optimum, and on a beam of waist 1.1 pupil radii the
    high-order modes' falls well below the flat-beam (typical) value.
    """
    from napari_reflao.correction import DEFAULT_CURVATURE, calibrate_curvature

    mic, use = beads_on_mirror
    truth_rig = _exc_static_rig(7105, rms_rad=0.3).with_values({"beam_apodisation": 0.8})
    truth = use(truth_rig)
    out = calibrate_excitation(mic, RigProfile.typical(), curvature_modes=(7, 9, 16, 20))
    assert out.curvature_frames == 9 and set(out.curvature) == {7, 9, 16, 20}
    assert out.profile.two_photon_curvature == out.curvature
    cancel = _padded(truth_rig.system_correction_rad)
    exact = calibrate_curvature(lambda c: truth(c + cancel).two_photon, 28, (7, 9, 16, 20),
                                bias_rad=0.7)
    for j, k in zip(exact.modes, exact.curvature_per_rad2, strict=True):
        assert out.curvature[j] == pytest.approx(k, rel=0.08), j
    assert exact.curvature_per_rad2[-1] < 0.8 * DEFAULT_CURVATURE[20]  # Z20: the rim's mode
    with pytest.raises(ValueError, match="curvature_bias_rad"):
        calibrate_excitation(mic, RigProfile.typical(), curvature_bias_rad=0.0)


def test_a_second_measurement_starts_from_the_first_and_changes_little(beads_on_mirror):
    mic, use = beads_on_mirror
    truth = use(_exc_static_rig(7102))
    first = calibrate_excitation(mic, RigProfile.typical())
    second = calibrate_excitation(mic, first.profile)
    # the second search ran with the first's correction shown: it found only a residual
    assert np.sqrt(np.sum(second.correction_rad[4:15] ** 2)) < 0.1
    assert second.signal_before > 0.95 * first.signal_after
    mic.use_rig(second.profile)
    assert truth(mic.system_exc_rad).two_photon > 0.95


def test_the_measured_profile_predicts_the_same_mirror_stacks():
    """A mirror sees (-1)^m exc + det: moving the excitation's part leaves its stacks alone."""
    rig = draw_rig(7103)
    names = [f"return_static_rad[Z{j}]" for j in MODES]
    mirror_only = rig.with_values({f"exc_static_rad[Z{j}]": 0.0 for j in MODES})
    mirror_only = mirror_only.with_values(dict(zip(names, rig.values(names), strict=True)))
    measured = mirror_only.with_excitation_static(
        _padded(np.asarray(rig.imperfections.exc_static_rad)), modes=MODES)
    np.testing.assert_allclose(measured.values(names), rig.values(names), atol=1e-12)
    np.testing.assert_allclose(measured.imperfections.exc_static_rad[4:15],
                               rig.imperfections.exc_static_rad[4:15], atol=1e-12)
    stacks = []
    for prof in (mirror_only, measured):
        m = ForwardModel(prof.params, prof.imperfections, 28)
        stacks.append(np.asarray(m.intensity_stack(np.zeros(28), np.zeros(28))))
    assert np.abs(stacks[0] - stacks[1]).max() < 2e-3 * stacks[1].max()


def test_a_dark_sample_is_refused_and_leaves_the_slm_as_it_was(tmp_path):
    mic = from_config(SIM_CFG)
    try:
        mic.core.setProperty(mic.bench, "Reflector", "Mirror")  # no beads: no fluorescence
        shown = np.zeros(28)
        shown[5] = 0.3
        mic.display(shown, None)
        with pytest.raises(DarkFrameError, match="dark"):
            calibrate_excitation(mic, _exc_static_rig(7104))
        np.testing.assert_array_equal(mic.exc_rad, shown)
        assert not mic.system_exc_rad.any()
        with pytest.raises(ValueError, match="bias_rad"):
            calibrate_excitation(mic, bias_rad=0.0)
        with pytest.raises(ValueError, match="modes"):
            calibrate_excitation(mic, modes=(1,))
    finally:
        mic.close()


def test_the_corrector_with_a_profile_shows_its_system_correction_and_models_the_rest():
    mic = from_config(SIM_CFG)
    try:
        rig = _exc_static_rig(7105)
        corr = Corrector.from_model(mic, "network2", rig=rig, refine=True)
        np.testing.assert_allclose(mic.system_exc_rad[:15], rig.system_correction_rad[:15])
        # the refinement models the rig as its patterns see it: the excitation's part cancelled
        assert corr.rig.imperfections.exc_static_rad == ()
        assert corr.refiner is not None
        assert corr.refiner.model.imperfections.exc_static_rad == ()
        # every correction is drawn through the profile's registration of each half
        from napari_reflao.optics.zernike import pupil_to_slm_matrix

        np.testing.assert_allclose(
            corr.slm_maps["exc"], pupil_to_slm_matrix(rig.imperfections.exc_registration, 28))
        assert Corrector.from_model(mic, "network2", rig=rig, register=False).slm_maps is None
        # no profile: guide stars take the registrations the model records (the rig it was
        # trained for); a mirror's shots are shown in the SLM's coordinates
        typical = Imperfections.typical()
        np.testing.assert_allclose(Corrector.from_model(mic, "network3-range").slm_maps["exc"],
                                   pupil_to_slm_matrix(typical.exc_registration, 28))
        assert Corrector.from_model(mic, "network2").slm_maps is None
        # and a profile without an excitation aberration shows none
        Corrector.from_model(mic, "network2", rig=RigProfile.typical())
        assert not mic.system_exc_rad.any()
    finally:
        mic.close()


def test_the_sample_s_pupil_phase_is_cancelled_only_when_drawn_through_the_registration():
    """The estimate is in pupil coordinates (the networks' labels, the refinement's unknown):
    the truth itself, shown as an SLM pattern, misses by the half's shift and rotation."""
    from napari_reflao.correction._estimate import Estimate
    from napari_reflao.devices import bench_of

    mic = from_config(SIM_CFG)
    try:
        core, bench = mic.core, mic.bench
        for name, value in (("Reflector", "Beads in agarose"), ("AberrationParity", "All"),
                            ("LayerDistance_um", 0.0), ("AberrationSpectrum", "Tissue"),
                            ("AberrationSeed", 9903), ("MirrorZ_um", 0.0),
                            ("AberrationRMS_rad", 1.5)):
            core.setProperty(bench, name, value)
        b = bench_of(core)
        truth = BenchTruth(b)
        s = _padded(np.asarray(b.sample.layer_rad, dtype=float)[:28])  # a pupil phase here
        s[:3] = 0.0
        after = {}
        for register in (True, False):
            corr = Corrector.from_model(mic, "network3-range", register=register)
            mic.display(None, None)
            corr.apply(Estimate(s, s.copy()))  # as if the estimate were exact
            after[register] = truth(mic.exc_rad).two_photon
        assert truth(None).two_photon < 0.1
        # drawn through the typical rig's registration (the bench's): close to diffraction
        # limited (the excitation SLM 25 mm off the conjugate plane keeps it below 1)
        assert after[True] > 0.97
        assert after[False] < after[True] - 0.03
    finally:
        mic.close()
