import numpy as np
import pytest

from napari_reflao.optics import phase_map, pupil_coordinates, pupil_disk
from napari_reflao.slm import (
    PatternRenderer,
    SLMGeometry,
    SLMLayout,
    check_frame,
    coefficient_vector,
    coefficients_from_frame,
    frame_from_coefficients,
    half_field_at,
    load_coefficients,
    phase_from_frame,
    save_coefficients,
)

QUANTUM = 2 * np.pi / 256  # one grey level


def _coeffs(seed, n=15, rms=1.0):
    c = np.random.default_rng(seed).normal(size=n)
    c[0] = 0
    return c * rms / np.linalg.norm(c)


def test_frame_is_8_bit_and_full_size():
    f = frame_from_coefficients(_coeffs(0), _coeffs(1))
    assert f.shape == (1152, 1920) and f.dtype == np.uint8


def test_round_trip_recovers_coefficients_to_within_quantisation():
    exc, det = _coeffs(2, rms=3.0), _coeffs(3, rms=2.0)
    back = coefficients_from_frame(frame_from_coefficients(exc, det), n_modes=15)
    assert np.abs(back[0] - exc).max() < QUANTUM
    assert np.abs(back[1] - det).max() < QUANTUM


def test_round_trip_with_a_moved_rotated_flipped_pupil_and_a_reduced_2pi_level():
    geo = SLMGeometry(centre_x_px=500, centre_y_px=560, radius_px=400, rotation_deg=12,
                      flip_x=True, grey_2pi=214)
    layout = SLMLayout(exc=geo)
    exc = _coeffs(4, rms=2.0)
    frame = frame_from_coefficients(exc, None, layout)
    assert frame[:, :960].max() <= 213
    back = coefficients_from_frame(frame, 15, layout)
    assert np.abs(back[0] - exc).max() < 2 * QUANTUM
    assert np.abs(back[1]).max() < 1e-9  # the flat half reads flat


def test_the_displayed_phase_is_the_wrapped_pattern():
    exc = _coeffs(5, rms=4.0)
    frame = frame_from_coefficients(exc, None)
    x, y = pupil_coordinates(96)
    mask = pupil_disk(96)
    field = half_field_at(frame, "exc", x, y)
    want = np.exp(1j * phase_map(exc, 96))
    assert np.abs(field - want)[mask].max() < 0.05  # grey level + bilinear interpolation


def test_lut_is_applied_on_display_and_undone_on_reading():
    lut = tuple((np.arange(256) * 3) % 256)  # a permutation
    layout = SLMLayout(lut=lut)
    exc = _coeffs(6)
    plain = frame_from_coefficients(exc, None)
    mapped = frame_from_coefficients(exc, None, layout)
    assert np.array_equal(mapped, np.asarray(lut, dtype=np.uint8)[plain])
    assert np.allclose(phase_from_frame(mapped, "exc", layout), phase_from_frame(plain, "exc"))


def test_fast_renderer_matches_the_reference_frame():
    exc, det = _coeffs(7, n=28, rms=3.0), _coeffs(8, n=28, rms=3.0)
    fast = PatternRenderer(n_modes=28).frame(exc, det)
    ref = frame_from_coefficients(exc, det)
    diff = np.abs(fast.astype(int) - ref.astype(int))
    diff = np.minimum(diff, 256 - diff)  # wrap-around
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3  # float32 rounding at level edges


def test_bad_frames_and_geometry_are_refused():
    with pytest.raises(ValueError, match=r"expected \(1152, 1920\)"):
        phase_from_frame(np.zeros((10, 10), np.uint8), "exc")
    with pytest.raises(ValueError, match="uint8"):
        phase_from_frame(np.zeros((1152, 1920), np.float32), "exc")
    with pytest.raises(ValueError, match="half must be"):
        SLMLayout().geometry("left")
    with pytest.raises(ValueError, match="grey_2pi"):
        SLMGeometry(grey_2pi=300)
    with pytest.raises(ValueError, match="NaN"):
        frame_from_coefficients(np.array([0, np.nan]), None)
    with pytest.raises(ValueError, match="renderer was built for"):
        PatternRenderer(n_modes=4).frame(np.zeros(6), None)


def test_a_coefficient_vector_is_padded_or_truncated_with_piston_held_at_zero():
    c = np.array([3.0, 0.1, -0.2])
    np.testing.assert_array_equal(coefficient_vector(c, 5), [0, 0.1, -0.2, 0, 0])
    np.testing.assert_array_equal(coefficient_vector(c, 2), [0, 0.1])
    np.testing.assert_array_equal(coefficient_vector(None, 4), np.zeros(4))  # None: flat
    out = coefficient_vector(c, 3)
    out[1] = 9.0
    assert c[1] == 0.1  # a fresh vector, never a view of the input
    with pytest.raises(ValueError, match="exc_rad contains NaN or inf"):
        coefficient_vector([0.0, np.inf], 28, "exc_rad")
    with pytest.raises(ValueError, match=r"det_rad must be a 1-D .* shape \(2, 3\)"):
        coefficient_vector(np.zeros((2, 3)), 28, "det_rad")
    with pytest.raises(ValueError, match="1-D"):
        coefficient_vector([], 28)


def test_the_frame_check_refuses_a_phase_map_and_a_wrong_size():
    frame = np.zeros((1152, 1920), np.uint8)
    assert check_frame(frame, (1152, 1920)) is frame
    with pytest.raises(ValueError, match="must be uint8 grey levels, got dtype float64"):
        # never cast: radians would become grey levels 0..6
        check_frame(frame.astype(float), (1152, 1920))
    with pytest.raises(ValueError, match=r"shape \(1152, 1920\), expected \(1080, 1920\)"):
        check_frame(frame, (1080, 1920))
    with pytest.raises(ValueError, match="uint8"):
        check_frame(frame.astype(bool), (1152, 1920))


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_coefficient_files_round_trip_both_halves(tmp_path, suffix):
    exc, det = np.zeros(28), np.zeros(28)
    exc[10], det[3] = 2.0, -1.0
    p = save_coefficients(tmp_path / f"c{suffix}", exc, det)
    got_exc, got_det = load_coefficients(p)
    np.testing.assert_array_equal(got_exc, exc)
    np.testing.assert_array_equal(got_det, det)


def test_a_json_coefficient_file_names_its_convention_and_keeps_extra_entries(tmp_path):
    import json

    p = save_coefficients(tmp_path / "c.json", [0.0, 1.0], [0.0, -1.0], content="prediction")
    d = json.loads(p.read_text())
    assert d["kind"] == "napari-reflao SLM coefficients" and "radians" in d["convention"]
    assert d["content"] == "prediction" and d["exc_rad"] == [0.0, 1.0]


def test_a_single_npy_vector_is_the_excitation_and_a_missing_half_is_flat(tmp_path):
    np.save(tmp_path / "exc.npy", np.array([0.0, 0.5, 0.25]))
    exc, det = load_coefficients(tmp_path / "exc.npy")
    np.testing.assert_array_equal(exc, [0.0, 0.5, 0.25])
    assert not det.any()
    (tmp_path / "exc.json").write_text('{"exc_rad": [0, 1]}')
    assert not load_coefficients(tmp_path / "exc.json")[1].any()


def test_bad_coefficient_files_are_refused(tmp_path):
    (tmp_path / "x.txt").write_text("1 2 3")
    with pytest.raises(ValueError, match=r"\.npy or \.json"):
        load_coefficients(tmp_path / "x.txt")
    with pytest.raises(ValueError, match=r"\.npy or \.json"):
        save_coefficients(tmp_path / "x.txt", [0.0], [0.0])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="not a coefficients file"):
        load_coefficients(tmp_path / "broken.json")
    (tmp_path / "nan.json").write_text('{"exc_rad": [0, NaN]}')
    with pytest.raises(ValueError, match="finite"):
        load_coefficients(tmp_path / "nan.json")
    np.save(tmp_path / "cube.npy", np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match=r"\(J,\) or \(2, J\)"):
        load_coefficients(tmp_path / "cube.npy")
