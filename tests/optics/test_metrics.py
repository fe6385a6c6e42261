import numpy as np
import pytest
from scipy.special import j1

from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    Sample,
    bead_image,
    bead_peak_signal,
    excitation_psf,
    excitation_strehl,
    focal_coordinates,
    phase_map,
    pupil_disk,
    rms_wavefront,
    strehl_ratio,
    two_photon_signal,
)

SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)
LAM = SMALL.lambda_over_na_um  # 1.15 um


@pytest.fixture(scope="module")
def ideal():
    return ForwardModel(SMALL, Imperfections.none(), n_modes=28)


def mode(j, amplitude_rad, n_modes=28):
    c = np.zeros(n_modes)
    c[j - 1] = amplitude_rad
    return c


def test_unaberrated_focus_is_diffraction_limited_by_every_measure(ideal):
    assert strehl_ratio(ideal.excitation_pupil(None))[0] == pytest.approx(1.0, abs=1e-12)
    assert excitation_strehl(ideal, None) == pytest.approx(1.0, abs=1e-12)
    assert two_photon_signal(ideal, None) == pytest.approx(1.0, abs=1e-12)
    assert bead_peak_signal(ideal, None) == pytest.approx(1.0, abs=1e-12)
    assert bead_peak_signal(ideal, None, order=1) == pytest.approx(1.0, abs=1e-12)
    on_axis = excitation_psf(ideal, None, coords=np.array([-0.25, 0.0, 0.25]))
    assert on_axis.shape == (3, 3)
    assert on_axis[1, 1] == pytest.approx(1.0, abs=1e-12)
    assert on_axis.max() == on_axis[1, 1]


@pytest.mark.parametrize("j", [7, 11, 22])
@pytest.mark.parametrize("sigma", [0.1, 0.2, 0.3])
def test_small_aberrations_follow_marechal(ideal, j, sigma):
    s = strehl_ratio(ideal.excitation_pupil(mode(j, sigma)))[0]
    assert s == pytest.approx(np.exp(-(sigma**2)), rel=0.01)
    assert s < 1.0


def test_on_axis_strehl_equals_pupil_strehl_for_an_ideal_instrument(ideal):
    rng = np.random.default_rng(0)
    c = rng.normal(0.0, 0.3, (6, 28))
    c[:, 0] = 0.0
    sample = Sample(exc_rad=mode(5, 0.4), mirror_z_um=0.3)
    from_pupil = strehl_ratio(ideal.excitation_pupil(c, sample))
    on_axis = excitation_strehl(ideal, c, sample)
    assert on_axis.shape == (6,)
    np.testing.assert_allclose(on_axis, from_pupil, rtol=1e-10)
    assert np.all(on_axis < 0.9)


def test_pupil_strehl_accepts_any_leading_shape_and_rejects_darkness():
    field = np.exp(1j * phase_map(np.array([[0, 0, 0, 0.2], [0, 0, 0.3, 0]]), 32)) * pupil_disk(32)
    assert strehl_ratio(field).shape == (2,)
    assert strehl_ratio(field[0]).shape == ()
    with pytest.raises(ValueError, match="zero everywhere"):
        strehl_ratio(np.zeros((8, 8), complex))
    with pytest.raises(ValueError, match="N, N"):
        strehl_ratio(np.ones(8))


def test_tilt_moves_the_focus_dimming_the_axis_but_not_the_two_photon_signal(ideal):
    # Z2 = 2x: the focus moves by c / pi (lambda / NA); the on-axis intensity follows the Airy
    # pattern, but a uniform fluorescent plane is excited equally wherever the focus is.
    for c2 in (0.5, 1.2):
        c = np.array([mode(2, c2), mode(3, c2)])
        airy = (2 * j1(2 * c2) / (2 * c2)) ** 2
        np.testing.assert_allclose(excitation_strehl(ideal, c), airy, rtol=0.01)
        np.testing.assert_allclose(two_photon_signal(ideal, c), 1.0, atol=1e-10)
        np.testing.assert_allclose(bead_peak_signal(ideal, c), 1.0, atol=2e-3)
    assert excitation_strehl(ideal, mode(2, 1.2)) < 0.2


def test_two_photon_signal_falls_as_the_aberration_grows(ideal):
    amplitudes = [0.25, 0.5, 1.0, 2.0]
    t = two_photon_signal(ideal, np.array([mode(11, a) for a in amplitudes]))
    assert np.all(t < 1.0)
    assert np.all(np.diff(t) < 0)
    assert t[-1] < 0.1


@pytest.mark.parametrize(("j", "low", "high"), [(4, 1.8, 1.95), (5, 1.5, 1.7), (22, 1.9, 2.05)])
def test_small_aberrations_cost_the_two_photon_signal_about_twice_the_strehl_loss(
    ideal, j, low, high
):
    # the light scattered out of the core barely excites the plane, and the core's intensity
    # enters squared: T ~ S^2 ~ exp(-2 sigma^2) for fine-grained (high-order) aberrations; for
    # low orders (defocus, astigmatism) part of the light stays near the core: 1.6-1.9 sigma^2
    sigma = 0.1
    c = mode(j, sigma)
    k_t = (1.0 - two_photon_signal(ideal, c)) / sigma**2
    k_s = (1.0 - excitation_strehl(ideal, c)) / sigma**2
    assert k_s == pytest.approx(1.0, abs=0.03)
    assert low < k_t < high


def test_quarter_lambda_over_na_sampling_integrates_the_two_photon_signal_exactly(ideal):
    c = mode(8, 1.0) + mode(12, -0.7)
    fine = focal_coordinates(4 * SMALL.pupil_size_px, 0.125)  # the same period, twice as fine
    ratio_fine = np.sum(excitation_psf(ideal, c, coords=fine) ** 2) / np.sum(
        excitation_psf(ideal, None, coords=fine) ** 2
    )
    assert two_photon_signal(ideal, c) == pytest.approx(ratio_fine, rel=1e-10)


def test_a_phase_aberration_conserves_the_energy_of_the_focus(ideal):
    c = np.array([mode(11, 1.5), mode(7, -2.0) + mode(6, 1.0), mode(2, 3.0)])
    energy = excitation_psf(ideal, c).sum(axis=(-2, -1))
    np.testing.assert_allclose(energy, excitation_psf(ideal, None).sum(), rtol=1e-10)


def test_rms_wavefront_is_the_pixel_rms_of_the_phase():
    rng = np.random.default_rng(1)
    c = rng.normal(0.0, 0.5, (5, 28))
    c[:, 0] = 0.0
    disk = pupil_disk(256)
    phi = phase_map(c, 256)[:, disk]
    np.testing.assert_allclose(rms_wavefront(c), phi.std(axis=-1), rtol=0.01)
    np.testing.assert_allclose(rms_wavefront(c), np.sqrt((phi**2).mean(axis=-1)), rtol=0.01)
    no_tilt = c.copy()
    no_tilt[:, 1:3] = 0.0
    np.testing.assert_allclose(rms_wavefront(c, exclude_tip_tilt=True), rms_wavefront(no_tilt))
    assert rms_wavefront(mode(1, 5.0)) == 0.0  # piston is invisible
    assert rms_wavefront(mode(4, -0.7)) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="NaN"):
        rms_wavefront([0.0, np.nan])


def test_an_unaberrated_bead_appears_where_it_is(ideal):
    pixel = 0.1
    s = focal_coordinates(60, pixel)  # pixel centres at +/-0.05, +/-0.15 ...
    bead = (s[40], s[12])  # (x, y) on a pixel centre
    img = bead_image(ideal, None, [bead], 6.0, pixel)
    assert img.shape == (60, 60)
    assert np.unravel_index(np.argmax(img), img.shape) == (12, 40)
    assert img.max() == pytest.approx(1.0, abs=1e-12)
    both = bead_image(ideal, None, [bead, (s[20], s[45])], 6.0, pixel)
    assert both.shape == (60, 60)
    np.testing.assert_allclose(both, img + bead_image(ideal, None, [(s[20], s[45])], 6.0, pixel))


def test_a_bead_image_is_the_point_reflected_psf_to_the_emission_order(ideal):
    c = mode(8, 1.0) + mode(5, 0.5)  # coma + astigmatism: not centro-symmetric
    n, pixel = 32, 0.2
    s = focal_coordinates(n, pixel)
    psf = excitation_psf(ideal, c, coords=s / LAM)
    for order in (1, 2):
        img = bead_image(ideal, c, [(0.0, 0.0)], n * pixel, pixel, order=order)
        np.testing.assert_allclose(img, psf[::-1, ::-1] ** order, atol=1e-12)
        assert not np.allclose(img, psf**order, atol=1e-3)


def test_tilt_shifts_the_bead_image_opposite_to_the_focus(ideal):
    shift_um = 0.5
    c2 = np.pi * shift_um / LAM  # focus moves by +0.5 um in x
    x0, y0 = 0.325, -0.425  # x0 - 0.5 and y0 on pixel centres
    img = bead_image(ideal, mode(2, c2), [(x0, y0)], 6.0, 0.05)
    s = focal_coordinates(img.shape[0], 0.05)
    w = img / img.sum()
    cx, cy = (w.sum(axis=0) * s).sum(), (w.sum(axis=1) * s).sum()
    assert cx == pytest.approx(x0 - shift_um, abs=0.01)
    assert cy == pytest.approx(y0, abs=0.01)
    assert img.max() == pytest.approx(1.0, abs=0.01)  # as bright, just elsewhere


def test_aberration_dims_the_bead_and_correction_restores_it(ideal):
    aberration = Sample(exc_rad=mode(11, 1.0) + mode(6, -0.8))
    correction = -aberration.exc_rad
    beads = [(0.0, 0.0), (1.0, -1.5)]
    before = bead_image(ideal, None, beads, 8.0, 0.2, sample=aberration)
    after = bead_image(ideal, correction, beads, 8.0, 0.2, sample=aberration)
    clean = bead_image(ideal, None, beads, 8.0, 0.2)
    assert before.max() < 0.5 * after.max()
    np.testing.assert_allclose(after, clean, atol=1e-10)
    peak = bead_peak_signal(ideal, np.array([np.zeros(28), correction]), sample=aberration)
    assert peak[0] < 0.5 and peak[1] == pytest.approx(1.0, abs=1e-9)
    # integrated two-photon brightness of a bead is the two-photon signal of a plane
    single = [(0.0, 0.0)]
    total = bead_image(ideal, None, single, 16.0, 0.2, sample=aberration).sum()
    total0 = bead_image(ideal, None, single, 16.0, 0.2).sum()
    assert total / total0 == pytest.approx(two_photon_signal(ideal, None, aberration), rel=0.01)


def test_batched_metrics_keep_the_batch_axis(ideal):
    c = np.array([np.zeros(28), mode(11, 0.5), mode(4, 1.0)])
    assert excitation_psf(ideal, c).shape == (3, 128, 128)
    assert excitation_strehl(ideal, c).shape == (3,)
    assert two_photon_signal(ideal, c).shape == (3,)
    assert bead_peak_signal(ideal, c).shape == (3,)
    img = bead_image(ideal, c, [(0.5, 0.2)], 4.0, 0.2)
    assert img.shape == (3, 20, 20)
    np.testing.assert_allclose(img[1], bead_image(ideal, c[1], [(0.5, 0.2)], 4.0, 0.2))
    np.testing.assert_allclose(two_photon_signal(ideal, c)[2], two_photon_signal(ideal, c[2]))


def test_metrics_see_through_a_finite_layer_and_an_off_conjugate_slm():
    model = ForwardModel(SMALL, Imperfections.typical(), n_modes=28)
    assert two_photon_signal(model, None) == pytest.approx(1.0, abs=1e-3)
    assert excitation_strehl(model, None) == pytest.approx(1.0, abs=1e-3)
    layer = Sample(layer_rad=mode(11, 0.8), layer_distance_um=500.0)
    assert excitation_strehl(model, None, layer) < 0.8
    assert two_photon_signal(model, None, layer) < 0.8
    s = focal_coordinates(15, 0.1)
    psf = excitation_psf(model, None, layer, coords=s / LAM)
    assert psf[7, 7] == pytest.approx(excitation_strehl(model, None, layer), rel=1e-9)


def test_bead_image_refuses_ghosts_and_bad_arguments(ideal):
    half_period_um = SMALL.focal_period / 2 * LAM  # 18.4 um
    with pytest.raises(ValueError, match="ghost"):
        bead_image(ideal, None, [(half_period_um, 0.0)], 4.0, 0.2)
    with pytest.raises(ValueError, match="beads_um"):
        bead_image(ideal, None, [0.0, 0.0], 4.0, 0.2)
    with pytest.raises(ValueError, match="pixel_um"):
        bead_image(ideal, None, [(0.0, 0.0)], 4.0, -0.2)
    with pytest.raises(ValueError, match="field_um"):
        bead_image(ideal, None, [(0.0, 0.0)], float("nan"), 0.2)
    with pytest.raises(ValueError, match="order"):
        bead_image(ideal, None, [(0.0, 0.0)], 4.0, 0.2, order=0)
    with pytest.raises(ValueError, match="beads_um"):
        bead_image(ideal, None, [(0.0, np.inf)], 4.0, 0.2)


def test_metrics_accept_a_torch_model(ideal):
    fast = ForwardModel(SMALL, Imperfections.none(), n_modes=28, backend="torch")
    c = np.array([mode(11, 0.5), mode(7, -0.4)])
    np.testing.assert_allclose(two_photon_signal(fast, c), two_photon_signal(ideal, c), rtol=1e-4)
    np.testing.assert_allclose(excitation_strehl(fast, c), excitation_strehl(ideal, c), rtol=1e-4)
    np.testing.assert_allclose(bead_peak_signal(fast, c), bead_peak_signal(ideal, c), rtol=1e-4)
    img = bead_image(fast, c[0], [(0.2, 0.3)], 3.0, 0.2)
    ref = bead_image(ideal, c[0], [(0.2, 0.3)], 3.0, 0.2)
    np.testing.assert_allclose(img, ref, atol=1e-5)
    reference = strehl_ratio(ideal.excitation_pupil(c))
    np.testing.assert_allclose(strehl_ratio(fast.excitation_pupil(c)), reference, rtol=1e-4)
