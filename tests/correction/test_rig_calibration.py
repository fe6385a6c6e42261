"""Calibrating the rig: the profile fitted to stacks of known patterns on a mirror (issue 26).

The rigs here are drawn around typical with their own seeds and held out of any tuning.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from napari_reflao.correction import (
    RigCalibrationError,
    calibrate_rig,
    calibration_patterns,
    fit_rig_profile,
    heldout_patterns,
)
from napari_reflao.optics import (
    CameraModel,
    ForwardModel,
    OpticalParams,
    RigProfile,
    Sample,
)

J = 15
SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)
SUBSET = ["det_registration.shift_x", "exc_registration.rotation_deg", "defocus_planes_rad[2]",
          "camera_shift_px[1].x", "camera_shift_px[1].y", "return_static_rad[Z5]",
          "return_static_rad[Z11]"]


def _rig(seed: int) -> RigProfile:
    gen = np.random.default_rng(seed)
    start = RigProfile.typical(SMALL)
    return start.with_values({
        "det_registration.shift_x": start.value("det_registration.shift_x") + gen.normal(0, 0.03),
        "exc_registration.rotation_deg": gen.normal(0.5, 1.5),
        "defocus_planes_rad[2]": 2.0 + gen.normal(0, 0.15),
        "camera_shift_px[1].x": gen.normal(0, 2.0),
        "camera_shift_px[1].y": gen.normal(0, 2.0),
        "return_static_rad[Z5]": gen.normal(0, 0.2),
        "return_static_rad[Z11]": gen.normal(0, 0.2),
    })


def _stacks(rig: RigProfile, exc, det, seed: int, sample: Sample | None = None) -> np.ndarray:
    model = ForwardModel(rig.params, rig.imperfections, J)
    i = model.intensity_stack(exc, det, sample)
    return np.asarray(model.render(i, CameraModel(), np.random.default_rng(seed)))


MODES = (4, 5, 6, 7)  # a shorter designed set than the default eight modes: a faster test


@pytest.fixture(scope="module")
def patterns():
    return calibration_patterns(J, modes=MODES), heldout_patterns(J, 4)


@pytest.fixture(scope="module")
def fits(patterns):
    """Four rigs drawn with their own seeds, each calibrated from the typical rig."""
    (exc, det), (he, hd) = patterns
    out = {}
    for seed in (261, 262, 263, 264):
        truth = _rig(seed)
        s, hs = _stacks(truth, exc, det, seed), _stacks(truth, he, hd, seed + 1000)
        out[seed] = truth, fit_rig_profile(s, exc, det, RigProfile.typical(SMALL),
                                           heldout=(hs, he, hd), n_modes=J, fit=SUBSET)
    return out


@pytest.mark.parametrize("seed", [261, 262, 263, 264])
def test_calibration_recovers_a_rig_within_its_stated_uncertainty(fits, seed):
    truth, out = fits[seed]
    z = (out.values - truth.values(out.names)) / out.sigma
    assert np.all(out.identified)
    assert np.all(np.abs(z) < 4), dict(zip(out.names, np.round(z, 1), strict=False))
    assert 0.9 < out.reduced_chi2 < 1.1  # at the noise floor
    assert out.heldout_reduced_chi2 < 1.1 < out.start_heldout_reduced_chi2
    assert out.improved
    # what was fitted is in the profile, with its sigma; the rest is the start's
    for name, v in zip(out.names, out.values, strict=False):
        assert out.profile.value(name) == pytest.approx(v)
        assert out.profile.sigma[name] > 0
    assert out.profile.value("exc_slm_offset_mm") == 25.0


def test_the_stated_uncertainty_covers_about_68_percent_of_the_errors(fits):
    zs = np.concatenate([(out.values - truth.values(out.names)) / out.sigma
                         for truth, out in fits.values()])
    inside = float(np.mean(np.abs(zs) < 1.0))
    assert 0.45 <= inside <= 0.9, inside  # 28 errors: 68 % +/- 2 binomial sigma



BRIGHT = ["beam_apodisation", "exc_registration.scale", "det_registration.scale",
          "defocus_planes_rad[0]"]


@pytest.fixture(scope="module")
def bright_fits(patterns):
    """Four more rigs, with the parameters that change mostly how bright a stack is fitted."""
    (exc, det), _ = patterns
    out = []
    for seed in (265, 266, 267, 268):
        gen = np.random.default_rng(seed)
        truth = _rig(seed).with_values({"beam_apodisation": gen.uniform(0.3, 0.6),
                                         "exc_registration.scale": 1 + gen.normal(0, 0.02),
                                         "det_registration.scale": 1 + gen.normal(0, 0.02)})
        s = _stacks(truth, exc, det, seed)
        out.append((truth, fit_rig_profile(s, exc, det, RigProfile.typical(SMALL), n_modes=J,
                                           fit=SUBSET + BRIGHT)))
    return out


def test_a_beam_and_scales_are_recovered_within_their_sigmas_though_exposure_absorbs_them(
        bright_fits):
    # the exposure and pedestal are solved per stack: a parameter's brightness-like part is
    # no information. Unprojected normal equations (before 2026-12-24) put the apodisation
    # 17-23 sigma off (covering 0.43 at 1 sigma) and stopped at the iteration limit
    zs = []
    for truth, out in bright_fits:
        z = (out.values - truth.values(out.names)) / out.sigma
        assert np.all(np.abs(z) < 4), dict(zip(out.names, np.round(z, 1), strict=False))
        assert out.iterations < 30
        zs.append(z)
    inside = float(np.mean(np.abs(np.concatenate(zs)) < 1.0))
    assert 0.5 <= inside <= 0.86, inside  # 44 errors: 68 % +/- 2.5 binomial sigma


def test_the_fit_grids_bias_is_measured_and_taken_out_where_the_rig_is_finer(patterns):
    # the rig on a 128-sample pupil (the simulator's grid), fitted on 64: the coarse model's
    # error moves the parameters by up to 1.5 sigma even on noise-free counts (the expected
    # counts, unrounded: 8-bit rounding of a smooth image is no white noise). The bootstrap at
    # the fitted profile measures that bias and takes it out.
    (exc, det), _ = patterns
    fine = OpticalParams(pupil_size_px=128, camera_size_px=64)
    truth = replace(_rig(311), params=fine).with_values({"beam_apodisation": 0.4})
    model = ForwardModel(truth.params, truth.imperfections, J)
    i = np.asarray(model.intensity_stack(exc, det, None), float)
    counts = np.minimum(i * (250.0 / i.reshape(len(i), -1).max(1))[:, None, None, None] + 2.0,
                        254.99)
    out = fit_rig_profile(counts, exc, det, RigProfile.typical(fine), n_modes=J,
                          fit=SUBSET + BRIGHT)
    want = truth.values(out.names)
    z_plain = (out.values + out.grid_bias - want) / out.sigma  # what the 64 px fit found
    z = (out.values - want) / out.sigma
    assert np.abs(z_plain).max() > 1.0, np.round(z_plain, 2)  # the grid's bias is real
    assert np.abs(z).max() < 0.25, np.round(z, 2)  # and gone
    assert out.profile.fit["fit_grid_px"] == 64 and out.profile.fit["heldout_grid_px"] == 128
    for row in out.table():
        assert row["grid_bias"] == pytest.approx(out.grid_bias[out.names.index(row["name"])])
    # on the fit's own grid there is nothing to take out
    same = fit_rig_profile(counts, exc, det, RigProfile.typical(SMALL), n_modes=J,
                           fit=["camera_shift_px[1].x"], max_iterations=2)
    assert not same.grid_bias.any() and same.profile.fit["grid_bias"] == {}


def test_the_nuisance_projection_leaves_nothing_along_a_stacks_brightness_or_offset():
    from napari_reflao.correction._rig_calibration import _Noise

    gen = np.random.default_rng(5)
    i = gen.uniform(0.0, 1.0, (3, 2, 4, 4))
    data = np.round(i * 200 + 2).astype(np.uint8)
    noise = _Noise(data, CameraModel())
    w = noise.weights(i * 200 + 2, np.full(3, 2.0))
    flat = i.reshape(3, -1)
    jac = np.stack([
        np.concatenate([flat[0] * 3.0, np.zeros_like(flat[1]), np.zeros_like(flat[2])]),
        np.concatenate([np.full_like(flat[0], 2.0), flat[1] * -1.0, np.full_like(flat[2], 5.0)]),
        gen.normal(size=flat.size),
    ])
    free = jac[2].copy()
    out = noise.project(jac, i, w)
    np.testing.assert_allclose(out[:2], 0.0, atol=1e-12)  # pure brightness / offset: nothing
    ww = w.reshape(3, -1)
    for k in range(3):  # the rest is W-orthogonal to each stack's i_k and 1
        part = out[2].reshape(3, -1)[k]
        assert abs((ww[k] * part * flat[k]).sum()) < 1e-9
        assert abs((ww[k] * part).sum()) < 1e-9
    assert np.linalg.norm(out[2]) < np.linalg.norm(free)

def test_stacks_the_rig_model_cannot_explain_are_refused(patterns):
    (exc, det), _ = patterns
    truth = _rig(281)
    # not a clean mirror: a strong coma-and-trefoil layer the profile has no place for
    layer = np.zeros(J)
    layer[[6, 7, 8]] = (0.9, -0.7, 0.6)
    s = _stacks(truth, exc, det, 281, Sample(exc_rad=layer, det_rad=-layer[::1] * 0.3))
    with pytest.raises(RigCalibrationError, match="does not explain the calibration stacks"):
        fit_rig_profile(s, exc, det, RigProfile.typical(SMALL), n_modes=J, fit=SUBSET,
                        max_iterations=4)


def test_bad_shapes_and_names_are_refused_before_fitting(patterns):
    (exc, det), _ = patterns
    s = np.zeros((exc.shape[0] - 1, 3, 64, 64), np.uint8)
    with pytest.raises(RigCalibrationError, match="must match"):
        fit_rig_profile(s, exc, det)
    s = np.zeros((exc.shape[0], 3, 64, 64), np.uint8)
    with pytest.raises(RigCalibrationError, match="fit must name parameters"):
        fit_rig_profile(s, exc, det, RigProfile.typical(SMALL), fit=["no_such"])


def test_calibrate_rig_on_the_simulated_microscope_counts_frames_and_restores_the_slm(tmp_path):
    from napari_reflao.acquisition import from_config

    truth = replace(_rig(291), params=OpticalParams())
    path = truth.save(tmp_path / "truth.rig.json")
    mic = from_config("mm_config/reflao_sim.cfg")
    try:
        mic.core.setProperty(mic.bench, "RigProfile", str(path))
        before = np.zeros(len(mic.exc_rad))
        before[4] = 0.3
        mic.display(before, None)
        counts = mic.counts
        lines: list[str] = []
        out = calibrate_rig(mic, RigProfile.typical(), n_heldout=4, progress=lines.append,
                            modes=MODES, n_modes=J, fit=SUBSET)
        assert out.frames == calibration_patterns(J, modes=MODES)[0].shape[0] + 4
        taken = mic.counts - counts
        assert taken.stacks == out.frames
        assert out.rig_time_s > 0
        np.testing.assert_allclose(mic.exc_rad[:J], before[:J])
        assert any(line.startswith("pattern") for line in lines)
        z = (out.values - truth.values(out.names)) / out.sigma
        assert np.all(np.abs(z) < 4), dict(zip(out.names, np.round(z, 1), strict=False))
        assert out.improved and out.heldout_reduced_chi2 < 1.2
        # the profile ends each half where the microscope's SLM pixels do
        assert out.profile.imperfections.exc_window == mic.layout.pupil_window("exc")
        assert out.profile.imperfections.det_window == mic.layout.pupil_window("det")
    finally:
        mic.close()


def test_the_simulated_bench_is_the_rig_a_profile_describes(tmp_path):
    from napari_reflao.acquisition import from_config

    truth = replace(_rig(301), params=OpticalParams())
    path = truth.save(tmp_path / "truth.rig.json")
    mic = from_config("mm_config/reflao_sim.cfg")
    try:
        mic.core.setProperty(mic.bench, "Noise", "Off")
        mic.core.setProperty(mic.bench, "RigProfile", str(path))
        got = mic.snap_stack().astype(float)
        model = ForwardModel(truth.params, truth.imperfections, J)
        want = np.asarray(model.render(model.intensity_stack(np.zeros(J), np.zeros(J)),
                                       CameraModel.noiseless()), float)
        assert np.abs(got - want).max() <= 1.0  # the 8-bit rounding of the same intensity
        with pytest.raises(Exception, match=r"not a rig profile"):
            bad = tmp_path / "bad.rig.json"
            bad.write_text("{}")
            mic.core.setProperty(mic.bench, "RigProfile", str(bad))
    finally:
        mic.close()
