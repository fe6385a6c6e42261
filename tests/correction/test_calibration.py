import numpy as np
import pytest

from napari_reflao.correction import (
    asymmetry,
    centre_slm_half,
    correspondence_matrix,
    load_matrix,
    save_matrix,
)
from napari_reflao.figures import matrix_figure
from napari_reflao.optics import parity_vector


def test_least_squares_recovers_a_known_correspondence():
    rng = np.random.default_rng(0)
    j = 15
    truth = np.diag(parity_vector(j))
    truth[0, 0] = 0
    exc = rng.normal(0, 0.5, (200, j))
    det = exc @ truth.T + rng.normal(0, 0.01, (200, j))
    m = correspondence_matrix(exc, det)
    assert np.abs(m - truth).max() < 0.01
    with pytest.raises(ValueError, match="at least J"):
        correspondence_matrix(exc[:5], det[:5])


def test_matrix_files_round_trip_and_refuse_a_wrong_size(tmp_path):
    m = np.diag(parity_vector(28))
    path = save_matrix(m, tmp_path / "m.json")
    assert np.array_equal(load_matrix(path, 28), m)
    with pytest.raises(ValueError, match="calibrate again"):
        load_matrix(path, 15)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not a correspondence matrix"):
        load_matrix(tmp_path / "bad.json")
    matrix_figure(m, tmp_path / "m.png")
    assert (tmp_path / "m.png").stat().st_size > 5000


def test_asymmetry_is_zero_for_a_point_symmetric_spot_and_ignores_its_position():
    yy, xx = np.indices((32, 32)) - 15.5
    spot = np.exp(-(xx**2 + yy**2) / 8)
    assert asymmetry(spot) < 1e-12
    shifted = np.roll(spot, 3, axis=1)
    assert asymmetry(shifted) < 1e-9
    comet = spot + 0.5 * np.exp(-((xx - 4) ** 2 + yy**2) / 2)
    assert asymmetry(comet) > 0.1


def test_centring_finds_a_deliberate_pupil_offset_within_2_px():
    from napari_reflao.acquisition import from_config
    from napari_reflao.devices import bench_of
    from napari_reflao.optics import Imperfections

    mic = from_config("mm_config/reflao_sim.cfg")
    try:
        bench = bench_of(mic.core)
        bench.imperfections = Imperfections.none()
        geo = bench.layout.exc
        bench.layout = bench.layout.with_geometry(
            "exc", centre_x_px=geo.centre_x_px + 10, centre_y_px=geo.centre_y_px - 7
        )
        res = centre_slm_half(mic, "exc", steps=7)
        assert abs(res.moved_px[0] - 10) <= 2 and abs(res.moved_px[1] + 7) <= 2
        assert res.asymmetry_after < res.asymmetry_before
    finally:
        mic.close()


def test_asymmetry_does_not_jump_between_snaps_of_the_same_pattern():
    # camera noise moves the centroid across half-pixel boundaries; the metric must not jump
    from napari_reflao.acquisition import from_config
    from napari_reflao.correction import centre_symmetric_pattern
    from napari_reflao.devices import bench_of
    from napari_reflao.optics import Imperfections

    mic = from_config("mm_config/reflao_sim.cfg")
    try:
        bench_of(mic.core).imperfections = Imperfections.none()
        geo = mic.layout.exc
        for dx in (0.0, 8.0, 16.0):
            mic.core.setProperty(mic.slm, "ExcCentreX_px", geo.centre_x_px + dx)
            mic.display(centre_symmetric_pattern(28, 4.0), None)
            values = np.array([asymmetry(mic.snap_stack()) for _ in range(12)])
            assert values.max() - values.min() < 0.1 * values.mean(), (dx, values)
    finally:
        mic.close()
