"""The simulated bench renders from SLM pixels: what it shows is what the forward model predicts."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.datasets import recipe_coefficients
from napari_reflao.devices import SimulatedBench, bench_sample, symmetry_breaking
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams, Sample
from napari_reflao.slm import PatternRenderer, SLMGeometry, SLMLayout, half_field_at

J = 15
SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)
GEOM = SLMGeometry(centre_x_px=80, centre_y_px=96, radius_px=70)
LAYOUT = SLMLayout(width_px=320, height_px=192, exc=GEOM, det=GEOM)


def coefficients(seed: int, rms: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    exc, det = np.zeros(J), np.zeros(J)
    exc[1:] = rng.normal(size=J - 1) * rms
    det[1:] = rng.normal(size=J - 1) * rms
    return exc, det


def bench(sample: Sample | None = None, **kw) -> SimulatedBench:
    kw.setdefault("settle_ms", 0.0)
    return SimulatedBench(
        SMALL, Imperfections.typical(), CameraModel.noiseless(), sample, LAYOUT, **kw
    )


@pytest.fixture(scope="module")
def renderer() -> PatternRenderer:
    return PatternRenderer(LAYOUT, n_modes=J)


@pytest.mark.parametrize(
    "sample",
    [
        Sample(),
        Sample(reflector="point", guide_star_um=(0.5, -0.3)),
        Sample(layer_rad=recipe_coefficients(1, J, 0.05), layer_distance_um=500.0),
    ],
    ids=["mirror", "guide-star", "layer"],
)
def test_the_bench_shows_what_the_forward_model_predicts_for_the_displayed_frame(
    renderer: PatternRenderer, sample: Sample
) -> None:
    exc, det = coefficients(3)
    b = bench(sample, precision="double")
    b.display(renderer.frame(exc, det))
    direct = ForwardModel(SMALL, Imperfections.typical(), J).intensity_stack(exc, det, sample)
    shown = b.intensity()
    peak = direct.max()
    # 8-bit phase quantisation of the frame: +/- pi/256 rad per SLM pixel
    assert np.abs(shown - direct).max() < 0.01 * peak
    # ... far below what a 5 % change of the coefficients does
    other = ForwardModel(SMALL, Imperfections.typical(), J).intensity_stack(1.05 * exc, det, sample)
    assert np.abs(other - direct).max() > 0.05 * peak
    # and the 8-bit images agree to a count
    assert (
        np.abs(b.stack().astype(int) - b.model.render(direct, CameraModel.noiseless())).max() <= 1
    )


def test_each_half_is_sampled_like_half_field_at_through_the_true_registration(
    renderer: PatternRenderer,
) -> None:
    b = bench()
    frame = renderer.frame(*coefficients(5, rms=1.5))
    b.display(frame)
    exc, det = b.slm_fields()
    m, imp = b.model, b.imperfections
    xe, ye = np.meshgrid(m.exc_slm_coords, m.exc_slm_coords)
    xd, yd = np.meshgrid(m.pupil_coords, m.pupil_coords)
    want_e = half_field_at(frame, "exc", *imp.exc_registration.to_slm(xe, ye), LAYOUT)
    want_d = half_field_at(frame, "det", *imp.det_registration.to_slm(xd, yd), LAYOUT)
    # single precision (the bench's model is single): |field| = 1, so 1e-6 is float32 rounding
    assert exc.dtype == np.complex64 and det.dtype == np.complex64
    np.testing.assert_allclose(exc, want_e, rtol=0, atol=1e-6)
    np.testing.assert_allclose(det, want_d, rtol=0, atol=1e-6)


def test_the_bench_renders_from_pixels_not_coefficients(renderer: PatternRenderer) -> None:
    exc, det = coefficients(7)
    b = bench()
    frame = renderer.frame(exc, det)
    b.display(frame)
    before = b.intensity().copy()
    tampered = frame.copy()
    tampered[:, : LAYOUT.width_px // 2] += 64  # a quarter wave more on the excitation half
    b.display(tampered)  # a uniform phase offset (piston) is invisible ...
    np.testing.assert_allclose(b.intensity(), before, atol=1e-4 * before.max())
    tampered[:, 70:90] += 100  # ... a phase step across the pupil is not
    b.display(tampered)
    assert np.abs(b.intensity() - before).max() > 0.05 * before.max()


def test_the_liquid_crystal_blends_old_into_new_while_it_settles(renderer: PatternRenderer) -> None:
    b = bench(settle_ms=10.0)
    a_frame, b_frame = renderer.frame(*coefficients(1)), renderer.frame(*coefficients(2))
    b.display(a_frame, now_s=0.0)
    settled_a = b.intensity(now_s=1.0).copy()
    b.display(b_frame, now_s=100.0)
    assert not b.is_settled(100.005)
    assert b.is_settled(100.010)
    assert b.settle_fraction(100.005) == pytest.approx(0.5)
    np.testing.assert_array_equal(b.intensity(now_s=100.0), settled_a)  # not started yet
    halfway = b.intensity(now_s=100.005)
    settled_b = b.intensity(now_s=100.011)
    scale = settled_b.max()
    assert np.abs(halfway - settled_a).max() > 0.02 * scale
    assert np.abs(halfway - settled_b).max() > 0.02 * scale
    assert np.abs(b.intensity(now_s=100.0099) - settled_b).max() < np.abs(halfway - settled_b).max()


def test_the_liquid_crystal_takes_the_short_way_round_the_phase_circle() -> None:
    b = bench(settle_ms=10.0)
    b.display(np.full(LAYOUT.shape, 250, dtype=np.uint8), now_s=0.0)
    b.display(np.full(LAYOUT.shape, 6, dtype=np.uint8), now_s=1.0)
    exc, _ = b.slm_fields(now_s=1.0051)  # halfway from 250 to 6 + 256: grey 256 = 0
    inside = np.abs(exc) > 0.99
    # float32 fields: grey 256 (= 2 pi) has an angle of 1.7e-7
    np.testing.assert_allclose(np.angle(exc[inside]), 0.0, atol=1e-6)


def test_one_render_serves_every_camera_plane(
    renderer: PatternRenderer, monkeypatch: pytest.MonkeyPatch
) -> None:
    b = bench()
    b.prerender = False
    b.display(renderer.frame(*coefficients(4)))
    calls = []
    real = b.model.intensity_stack_from_fields
    monkeypatch.setattr(
        b.model, "intensity_stack_from_fields", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    planes = [b.plane_image(k) for k in range(3)]
    assert len(calls) == 1
    # auto-exposure is over the whole stack, as ForwardModel.render does
    np.testing.assert_array_equal(np.stack(planes), b.stack())
    b.sample = bench_sample("mirror", mirror_z_um=1.0)  # a new sample renders again
    b.plane_image(0)
    assert len(calls) == 2


def test_a_displayed_frame_is_prerendered_inside_the_settle_window(
    renderer: PatternRenderer, monkeypatch: pytest.MonkeyPatch
) -> None:
    b = bench(settle_ms=5.0)
    b.display(renderer.frame(*coefficients(6)), now_s=0.0)

    def no_render(*a, **k):
        raise AssertionError("rendered again")

    monkeypatch.setattr(b.model, "intensity_stack_from_fields", no_render)
    assert b.intensity(now_s=1.0).shape == (3, 64, 64)  # the settled stack was ready


def test_the_sensor_holds_the_plane_at_its_centre_and_dark_noise_elsewhere(
    renderer: PatternRenderer,
) -> None:
    b = SimulatedBench(
        SMALL, Imperfections.none(), CameraModel(), None, LAYOUT, settle_ms=0, seed=1
    )
    b.display(renderer.frame(*coefficients(8)))
    img = b.sensor_image(1, (480, 640))
    assert img.shape == (480, 640) and img.dtype == np.uint8
    crop = img[240 - 32 : 240 + 32, 320 - 32 : 320 + 32]
    assert crop.max() > 200  # auto-exposed to 240
    dark = np.concatenate([img[:100].ravel(), img[-100:].ravel()])
    assert 1.0 < dark.mean() < 3.0 and dark.max() < 10  # 2 counts background, 0.6 read noise


def test_fixed_exposure_and_gain_scale_the_counts(renderer: PatternRenderer) -> None:
    b = bench()
    b.display(renderer.frame(*coefficients(9)))
    one = b.plane_image(1, scale=50.0).astype(float)
    two = b.plane_image(1, scale=50.0, gain=2.0).astype(float)
    lit = (one > 20) & (one < 120)
    np.testing.assert_allclose(two[lit], 2 * one[lit], atol=1.0)
    b.manual_exposure = True
    b.brightness_counts_per_ms = 5.0
    assert b.camera_scale(10.0) == 50.0
    np.testing.assert_array_equal(b.plane_image(1, scale=b.camera_scale(10.0)), one)


def test_a_new_camera_plane_is_added_to_the_rendered_stack() -> None:
    b = bench()
    assert b.plane_index(2.0) == 2
    assert b.plane_index(-3.5) == 3
    assert b.defocus_planes_rad == (-2.0, 0.0, 2.0, -3.5)
    assert b.intensity().shape == (4, 64, 64)


def test_frames_of_the_wrong_shape_or_dtype_are_refused() -> None:
    b = bench()
    with pytest.raises(ValueError, match=r"shape \(10, 10\)"):
        b.display(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        b.display(np.zeros(LAYOUT.shape, np.float64))


def test_reflectors_map_onto_the_optics_sample() -> None:
    assert bench_sample("mirror").reflector == "mirror"
    assert bench_sample("beads on mirror").reflector == "mirror"
    assert bench_sample("guide star").reflector == "point"
    assert bench_sample("beads in agarose").reflector == "point"
    s = bench_sample("mirror", aberration_scale=0.2, aberration_seed=4, layer_distance_um=500.0)
    np.testing.assert_array_equal(s.layer_rad, recipe_coefficients(4, 28, 0.2))
    assert s.layer_distance_um == 500.0
    assert (
        bench_sample("mirror", aberration_scale=0.2, layer_distance_um=0).layer_distance_um is None
    )
    assert bench_sample("mirror").layer_rad is None
    with pytest.raises(ValueError, match="reflector"):
        bench_sample("sponge")


def test_symmetry_breaking_switches_choose_the_true_imperfections() -> None:
    assert symmetry_breaking("typical") == Imperfections.typical()
    assert symmetry_breaking("none").is_ideal
    reg = symmetry_breaking("registration only")
    assert reg.exc_slm_offset_mm == 0 and not reg.exc_registration.is_identity
    off = symmetry_breaking("off-conjugate only")
    assert off.exc_slm_offset_mm == 25.0 and off.exc_registration.is_identity
    with pytest.raises(ValueError, match="symmetry breaking"):
        symmetry_breaking("some")


def test_where_the_beam_overfills_a_half_the_model_ends_the_half_where_its_pixels_do() -> None:
    # an excitation half 160 px wide holding a 76 px pupil radius: its pixels end 1.04 radii
    # from the pattern's centre, inside the beam (beam_fill 1.25); shifted, closer still
    from dataclasses import replace

    from napari_reflao.optics import Registration

    g = SLMGeometry(centre_x_px=80, centre_y_px=96, radius_px=76)
    layout = SLMLayout(width_px=320, height_px=192, exc=g, det=g)
    imp = replace(Imperfections.typical(), exc_registration=Registration(shift_x=0.06,
                                                                         rotation_deg=0.5))
    b = SimulatedBench(SMALL, imp, CameraModel.noiseless(), Sample(), layout, settle_ms=0.0,
                       precision="double")
    assert b.true_imperfections.exc_window == layout.pupil_window("exc")
    exc = np.zeros(J)
    exc[[5, 7]] = (0.5, 1.0)
    b.display(PatternRenderer(layout, n_modes=J).frame(exc, np.zeros(J)))
    shown = b.intensity()
    windowed = b.reference_model(J).intensity_stack(exc, None)
    unbounded = ForwardModel(SMALL, imp, J).intensity_stack(exc, None)
    peak = unbounded.max()
    assert np.abs(shown - windowed).max() < 0.0015 * peak  # the 8-bit quantisation's level
    assert np.abs(shown - unbounded).max() > 2.5 * np.abs(shown - windowed).max()
