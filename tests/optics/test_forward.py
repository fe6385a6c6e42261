"""The forward model against closed-form optics and the symmetries of reflection."""

import numpy as np
import pytest

from napari_reflao.optics import (
    CameraModel,
    ForwardModel,
    Imperfections,
    OpticalParams,
    PhaseStepError,
    Registration,
    Sample,
    fit_coefficients,
    mirror_defocus_phase,
    parity,
    pupil_polar,
)

J = 15
SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)


@pytest.fixture(scope="module")
def ideal():
    return ForwardModel(SMALL, Imperfections.none(), n_modes=J)


def mode(j, a, n=J):
    c = np.zeros(n)
    c[j - 1] = a
    return c


def test_airy_first_zero_at_0_61_lambda_over_na(ideal):
    u = np.linspace(0.4, 0.8, 401)
    e_axis = ideal.excitation_field(np.zeros(J), coords=np.concatenate([[0.0], u]))[0]
    profile = np.abs(e_axis[0, 1:]) ** 2  # y = 0, x along u
    assert u[np.argmin(profile)] == pytest.approx(0.6098, abs=0.005)
    assert profile.min() < 1e-4


def test_unaberrated_focus_is_normalised_to_one(ideal):
    assert abs(ideal.excitation_on_axis(np.zeros(J))[0]) ** 2 == pytest.approx(1.0, rel=1e-9)


def test_mirror_returns_the_point_inverted_excitation_pupil(ideal):
    # The collection transform of the focal field, done explicitly, equals the flip.
    rng = np.random.default_rng(0)
    c = rng.normal(0, 0.5, J)
    c[0] = 0
    pupil = ideal.excitation_pupil(c)[0]
    coll = np.exp(-2j * np.pi * np.outer(ideal._r, ideal.full_focal_coords)) * 0.25
    e = ideal.excitation_field(c)[0] * ideal._plan.e0
    back = coll @ e @ coll.T
    assert np.allclose(back, pupil[::-1, ::-1], atol=1e-10)


@pytest.mark.parametrize("j", [4, 5, 11, 12])
def test_even_modes_double_on_reflection(ideal, j):
    s = mode(j, 0.4)
    through_sample = ideal.intensity_stack(None, None, Sample(exc_rad=s, det_rad=s))
    doubled_on_slm = ideal.intensity_stack(None, 2 * s)
    assert np.allclose(through_sample, doubled_on_slm, atol=1e-12)
    assert not np.allclose(through_sample, ideal.intensity_stack(None, None), atol=1e-3)


@pytest.mark.parametrize("j", [2, 7, 8, 9])
def test_odd_modes_cancel_on_reflection(ideal, j):
    s = mode(j, 0.8)
    through_sample = ideal.intensity_stack(None, None, Sample(exc_rad=s, det_rad=s))
    assert np.allclose(through_sample, ideal.intensity_stack(None, None), atol=1e-12)


def test_correspondence_matrix_is_diag_minus_one_to_the_m(ideal):
    # exc modulation c is seen exactly as det modulation (-1)^m c on a mirror
    for j in range(2, J + 1):
        c = mode(j, 0.7)
        seen_from_exc = ideal.intensity_stack(c, None)
        seen_from_det = ideal.intensity_stack(None, parity(j) * c)
        wrong_sign = ideal.intensity_stack(None, -parity(j) * c)
        assert np.allclose(seen_from_exc, seen_from_det, atol=1e-12), j
        if j not in (2, 3):  # a tilt only moves the spot: compare a shifted pattern
            assert not np.allclose(seen_from_exc, wrong_sign, atol=1e-4), j


def test_a_mirror_cannot_tell_which_path_carries_an_aberration(ideal):
    # exc = a, det = b and exc = P b, det = P a (P = diag((-1)^m)) give the same stack: the
    # cameras see P exc + det alone. A training prior that draws both paths alike with random
    # signs (the paper's independent recipe) is unchanged by that swap too, so no estimator can
    # beat splitting the sum (docs/paper.md, "What the simulator says about separation")
    rng = np.random.default_rng(4)
    p = np.array([parity(j) for j in range(1, J + 1)], float)
    a, b = rng.normal(0, 0.3, J), rng.normal(0, 0.3, J)
    a[0] = b[0] = 0.0
    one, swapped = ideal.intensity_stack(a, b), ideal.intensity_stack(p * b, p * a)
    assert np.allclose(one, swapped, atol=1e-12)
    typical = ForwardModel(SMALL, Imperfections.typical(), n_modes=J)  # a real rig breaks it
    assert not np.allclose(typical.intensity_stack(a, b), typical.intensity_stack(p * b, p * a),
                           atol=1e-6)


@pytest.mark.parametrize("j", [5, 6, 11])
def test_in_focus_image_cannot_tell_sign_of_an_even_mode_but_outer_planes_can(ideal, j):
    plus = ideal.intensity_stack(None, mode(j, 0.8))
    minus = ideal.intensity_stack(None, mode(j, -0.8))
    assert np.allclose(plus[1], minus[1], atol=1e-12)
    assert not np.allclose(plus[0], minus[0], atol=1e-3)
    assert np.allclose(plus[0], minus[2], atol=1e-12)  # the outer planes swap
    assert np.allclose(plus[2], minus[0], atol=1e-12)


def test_mirror_defocus_is_about_1_05_rad_of_z4_per_micrometre_round_trip():
    p = OpticalParams()
    rho, _ = pupil_polar(256)
    phase = 2 * mirror_defocus_phase(rho, 1.0, p.wavelength_um, p.na, p.n_immersion)
    c = fit_coefficients(np.where(rho <= 1, phase, 0), 11)
    assert abs(c[3]) == pytest.approx(1.05, abs=0.02)
    assert abs(c[10]) < 0.1 * abs(c[3])  # some primary spherical, as expected at NA 0.8


def test_moving_the_mirror_defocuses_the_return(ideal):
    at_focus = ideal.intensity_stack(None, None)
    moved = ideal.intensity_stack(None, None, Sample(mirror_z_um=1.0))
    assert moved[1].max() < 0.5 * at_focus[1].max()
    # +z and -z are distinguished by which outer plane is sharper
    back = ideal.intensity_stack(None, None, Sample(mirror_z_um=-1.0))
    assert np.allclose(moved[0], back[2], rtol=0.05, atol=0.01 * moved.max())


def test_layer_model_tends_to_the_pupil_model_far_from_the_reflector(ideal):
    lay = mode(7, 1.5) + mode(11, 1.0)
    pupil_model = ideal.intensity_stack(None, None, Sample(layer_rad=lay))
    err = []
    for dist in (100.0, 500.0, 5000.0, 1e5):
        layer = ideal.intensity_stack(None, None, Sample(layer_rad=lay, layer_distance_um=dist))
        err.append(np.abs(layer - pupil_model).max())
    assert err == sorted(err, reverse=True)
    assert err[-1] < 1e-3 * pupil_model.max()
    assert err[0] > 1e-2 * pupil_model.max()  # at 100 um it is a different image


def test_layer_model_tends_to_the_pupil_model_as_the_layer_weakens(ideal):
    err = []
    for a in (1.5, 0.5, 0.1):
        lay = mode(7, a) + mode(11, a)
        pm = ideal.intensity_stack(None, None, Sample(layer_rad=lay))
        lm = ideal.intensity_stack(None, None, Sample(layer_rad=lay, layer_distance_um=500.0))
        err.append(np.abs(lm - pm).max())
    assert err == sorted(err, reverse=True)
    assert err[-1] < 0.1 * err[0]


def test_strong_odd_layer_aberration_fails_to_cancel_near_the_reflector(ideal):
    # The paper's Fig. 1e: odd modes cancel when weak, not when strong and the layer is close.
    clean = ideal.intensity_stack(None, None)
    weak = ideal.intensity_stack(None, None, Sample(layer_rad=mode(7, 0.3), layer_distance_um=500))
    strong = ideal.intensity_stack(
        None, None, Sample(layer_rad=mode(7, 4.0), layer_distance_um=500)
    )
    assert np.abs(weak - clean).max() < 0.02
    assert np.abs(strong - clean).max() > 0.1


def test_point_guide_star_image_shows_only_detection_aberrations(ideal):
    star = Sample(reflector="point")
    det = mode(6, 0.6)
    clean_exc = ideal.intensity_stack(None, det, star)
    aberrated_exc = ideal.intensity_stack(mode(8, 0.9) + mode(11, 0.5), det, star)
    scale = aberrated_exc.max() / clean_exc.max()
    assert scale < 0.9  # less light reaches the star ...
    assert np.allclose(aberrated_exc, scale * clean_exc, rtol=1e-9, atol=1e-12)  # ... same shape


def test_point_guide_star_has_no_pupil_inversion(ideal):
    # an odd sample aberration does not cancel for a point scatterer
    s = mode(8, 0.8)
    star = ideal.intensity_stack(None, None, Sample(reflector="point", exc_rad=s, det_rad=s))
    as_det = ideal.intensity_stack(None, s, Sample(reflector="point"))
    scale = star.max() / as_det.max()
    assert np.allclose(star, scale * as_det, atol=1e-12)


def test_offset_guide_star_moves_the_image(ideal):
    p = ideal.params
    shift_um = 8 * p.camera_pixel_um
    img = ideal.intensity_stack(None, None, Sample(reflector="point", guide_star_um=(shift_um, 0)))
    y, x = np.unravel_index(np.argmax(img[1]), img[1].shape)
    centre = (p.camera_size_px - 1) / 2
    assert abs(abs(x - centre) - 8) <= 1.0 and abs(y - centre) <= 1.0


def test_bead_image_broadens_with_size_and_sharpens_with_two_photon_emission(ideal):
    def width(img):
        prof = img[1].sum(axis=0)
        u = np.arange(prof.size)
        mu = (prof * u).sum() / prof.sum()
        return np.sqrt((prof * (u - mu) ** 2).sum() / prof.sum())

    small = ideal.intensity_stack(None, None, Sample(reflector="bead", bead_diameter_um=0.5))
    big = ideal.intensity_stack(None, None, Sample(reflector="bead", bead_diameter_um=4.0))
    lin = ideal.intensity_stack(None, None, Sample(reflector="bead", bead_diameter_um=4.0))
    two = ideal.intensity_stack(
        None, None, Sample(reflector="bead", bead_diameter_um=4.0, emission_order=2)
    )
    assert width(big) > width(small)
    assert width(two) < width(lin)  # only the focal volume emits, more tightly for 2p


def test_pinhole_clips_the_wings_of_an_aberrated_return():
    coeffs = mode(9, 2.0) + mode(12, 1.5)
    open_ = ForwardModel(SMALL, Imperfections.none(), n_modes=J).intensity_stack(None, coeffs)
    pin = ForwardModel(SMALL.with_(pinhole_diameter=3.0), Imperfections.none(), n_modes=J)
    huge = ForwardModel(SMALL.with_(pinhole_diameter=1e4), Imperfections.none(), n_modes=J)
    assert pin.intensity_stack(None, coeffs)[1].sum() < 0.9 * open_[1].sum()
    assert np.allclose(huge.intensity_stack(None, coeffs), open_, atol=1e-9)


def test_mis_registered_excitation_half_breaks_the_correspondence():
    imp = Imperfections(exc_registration=Registration(shift_x=0.05, shift_y=-0.03))
    model = ForwardModel(SMALL, imp, n_modes=J)
    c = mode(8, 1.0)
    assert not np.allclose(
        model.intensity_stack(c, None), model.intensity_stack(None, -c), atol=1e-3
    )


def test_off_conjugate_excitation_slm_breaks_the_correspondence_and_vanishes_at_zero():
    c = mode(7, 1.5) + mode(12, 1.0)
    ideal = ForwardModel(SMALL, Imperfections.none(), n_modes=J)
    near = ForwardModel(SMALL, Imperfections(exc_slm_offset_mm=1e-6), n_modes=J)
    far = ForwardModel(SMALL, Imperfections(exc_slm_offset_mm=40.0), n_modes=J)
    assert np.allclose(near.intensity_stack(c, None), ideal.intensity_stack(c, None), atol=1e-6)
    equivalent_det = c * np.array([parity(j) for j in range(1, J + 1)])
    assert not np.allclose(
        far.intensity_stack(c, None), far.intensity_stack(None, equivalent_det), atol=1e-3
    )


def test_torch_equals_numpy_within_float32_tolerance():
    import torch
    rng = np.random.default_rng(3)
    exc = rng.normal(0, 0.3, (4, J))
    det = rng.normal(0, 0.3, (4, J))
    exc[:, 0] = det[:, 0] = 0
    sample = Sample(layer_rad=mode(7, 1.0), layer_distance_um=500.0)
    ref = ForwardModel(SMALL, Imperfections.typical(), n_modes=J)
    fast = ForwardModel(SMALL, Imperfections.typical(), n_modes=J, backend="torch")
    for s in (None, sample, Sample(reflector="point"), Sample(reflector="bead")):
        a = ref.intensity_stack(exc, det, s)
        b = fast.intensity_stack(torch.as_tensor(exc), det, s).numpy()
        assert b.dtype == np.float32
        assert np.abs(a - b).max() < 2e-5 * max(1.0, a.max())
    cam = CameraModel.noiseless()
    assert (
        np.array_equal(
            ref.render(ref.intensity_stack(exc, det), cam),
            fast.render(fast.intensity_stack(exc, det), cam).numpy(),
        )
        or np.abs(
            ref.render(ref.intensity_stack(exc, det), cam).astype(int)
            - fast.render(fast.intensity_stack(exc, det), cam).numpy().astype(int)
        ).max()
        <= 1
    )


def test_camera_is_8_bit_with_auto_exposure_and_seeded_noise(ideal):
    inten = ideal.intensity_stack(np.zeros((2, J)), None)
    clean = ideal.render(inten, CameraModel.noiseless())
    assert clean.dtype == np.uint8 and clean.shape == (2, 3, 64, 64)
    assert clean.max() == 240
    a = ideal.render(inten, CameraModel(), rng=7)
    b = ideal.render(inten, CameraModel(), rng=7)
    c = ideal.render(inten, CameraModel(), rng=8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(a.astype(float).mean() - clean.astype(float).mean() - 2.0) < 0.5  # background


def test_camera_noise_has_the_shot_and_read_noise_variance(ideal):
    # a uniform signal of S counts: mean S + background, variance S / (photons per count)
    # + read noise^2 + 1/12 (rounding to integer counts), as a camera's photon transfer curve
    cam = CameraModel(exposure=60.0)  # counts per unit intensity
    inten = np.full((64, 3, 64, 64), 1.0, dtype=np.float32)
    img = ideal.render(inten, cam, rng=3).astype(float)
    s = 60.0
    var = s / cam.photons_per_count + cam.read_noise_counts**2 + 1.0 / 12.0
    assert abs(img.mean() - (s + cam.background_counts)) < 0.01
    assert abs(img.var() / var - 1.0) < 0.01  # 786 432 pixels: +/- 0.2 % statistical error
    # and the shape: a Gaussian's fraction within one standard deviation
    within = np.mean(np.abs(img - img.mean()) <= np.sqrt(var))
    assert abs(within - 0.6827) < 0.01


def test_the_normal_table_is_a_unit_gaussian():
    from napari_reflao.optics._backend import normal_table

    z = normal_table().astype(float)
    assert z.size == 1 << 16 and np.all(np.diff(z) > 0)
    assert abs(z.mean()) < 1e-12 and abs(np.mean(z**2) - 1.0) < 1e-6
    assert np.allclose(z, -z[::-1], atol=1e-6)  # symmetric
    from math import erf, sqrt

    cdf = np.array([0.5 * (1 + erf(v / sqrt(2))) for v in z[::257]])
    expected = (np.arange(z.size)[::257] + 0.5) / z.size
    assert np.abs(cdf - expected).max() < 2e-5  # equiprobable bins


def test_bad_inputs_name_the_problem(ideal):
    with pytest.raises(ValueError, match="exc_rad contains NaN"):
        ideal.intensity_stack(np.full(J, np.nan), None)
    with pytest.raises(ValueError, match="n_modes"):
        ideal.intensity_stack(np.zeros(J + 1), None)
    with pytest.raises(ValueError, match=r"shape \(J,\) or \(B, J\)"):
        ideal.intensity_stack(np.zeros((2, 2, J)), None)
    with pytest.raises(ValueError, match="exceeds the focal-field period"):
        OpticalParams(pupil_size_px=64, camera_size_px=192)
    with pytest.raises(PhaseStepError, match="between neighbouring pupil pixels"):
        ideal.intensity_stack(None, mode(15, 40.0))
    with pytest.raises(ValueError, match="reflector"):
        Sample(reflector="glass")
    with pytest.raises(ValueError, match="layer_distance_um"):
        ideal.intensity_stack(None, None, Sample(layer_rad=mode(7, 1.0), layer_distance_um=1.0))


def test_slm_fields_and_coefficients_give_the_same_images():
    rng = np.random.default_rng(5)
    c, d = rng.normal(0, 0.4, (2, 3, J))
    for imp in (Imperfections.none(), Imperfections.typical()):
        model = ForwardModel(SMALL, imp, n_modes=J)
        direct = model.intensity_stack(c, d)
        via_fields = model.intensity_stack_from_fields(
            model.slm_field(c, "exc"), model.slm_field(d, "det")
        )
        assert np.allclose(direct, via_fields, atol=1e-12)
    with pytest.raises(ValueError, match="det_field must have shape"):
        model.intensity_stack_from_fields(model.slm_field(c, "exc"), np.ones((5, 5)))


def test_fast_fft_camera_path_equals_the_matrix_dft():
    model = ForwardModel(SMALL, Imperfections.typical(), n_modes=J)
    assert model._fft_factors() is not None  # pitch 1/4 on N=64: the FFT path applies
    rng = np.random.default_rng(9)
    pupil = model.excitation_pupil(rng.normal(0, 0.5, (2, J)))
    fast = model.camera_fields(pupil)
    model._cache["fft_factors"] = None  # force the matrix DFT
    exact = model.camera_fields(pupil)
    assert np.allclose(fast, exact, atol=1e-10)
    odd_pitch = ForwardModel(SMALL.with_(camera_pitch=0.3), Imperfections.none(), n_modes=J)
    assert odd_pitch._fft_factors() is None
