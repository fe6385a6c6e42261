"""A store drawn over a range records its draw, resumes only with it, and is refused up front
when its pupil grid cannot sample its strongest sample."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.datasets import Draw, draw_modulations, generate_dataset, open_store
from napari_reflao.datasets._sampling import check_pupil_sampling
from napari_reflao.optics import Imperfections, OpticalParams, PhaseStepError

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
RANGE = Draw.parse("log-uniform:0.05:0.3", "smooth,tissue", near_zero=0.2)
KW = {"kind": "detection", "seed": 5, "n_modes": 8, "params": TINY, "chunk_size": 8}


def test_a_range_store_holds_the_draws_of_its_seed_and_records_the_draw(tmp_path):
    path = tmp_path / "range.zarr"
    generate_dataset(path, n_samples=12, draw=RANGE, **KW)
    store = open_store(path)
    _, coeffs = store.read()
    expected = draw_modulations("detection", 5, 0, 12, 8, 0.25, 0.3, RANGE).astype(np.float32)
    np.testing.assert_array_equal(coeffs, expected)
    assert store.attrs["draw"] == RANGE.to_plain() and store.draw == RANGE
    # a recipe store records no draw, as every store before draws
    generate_dataset(tmp_path / "recipe.zarr", n_samples=4, **KW)
    plain = open_store(tmp_path / "recipe.zarr")
    assert "draw" not in plain.attrs and plain.draw.is_recipe


def test_a_range_store_resumes_only_with_its_own_draw(tmp_path):
    path = tmp_path / "range.zarr"
    generate_dataset(path, n_samples=8, draw=RANGE, **KW)
    with pytest.raises(ValueError, match="its draw"):
        generate_dataset(path, n_samples=16, resume=True, **KW)  # the recipe now
    other = Draw.parse("log-uniform:0.05:0.4", "smooth,tissue", near_zero=0.2)
    with pytest.raises(ValueError, match="draw"):
        generate_dataset(path, n_samples=16, resume=True, draw=other, **KW)
    generate_dataset(path, n_samples=16, resume=True, draw=RANGE, **KW)
    _, coeffs = open_store(path).read()
    expected = draw_modulations("detection", 5, 0, 16, 8, 0.25, 0.3, RANGE).astype(np.float32)
    np.testing.assert_array_equal(coeffs, expected)


def test_a_draw_too_strong_for_the_grid_is_refused_before_rendering_naming_the_grid(tmp_path):
    strong = Draw.parse("fixed:6", "recipe")
    path = tmp_path / "strong.zarr"
    with pytest.raises(PhaseStepError, match=r"32 px pupil grid.*use a pupil grid of (\d+) px"):
        generate_dataset(path, n_samples=6, draw=strong, **KW)
    assert not path.exists()  # nothing was made
    c = draw_modulations("detection", 5, 0, 6, 8, draw=strong)
    try:
        check_pupil_sampling(c, TINY, Imperfections.typical())
    except PhaseStepError as e:
        need = int(str(e).split("use a pupil grid of ")[1].split(" px")[0])
    # the grid it names samples every one of them, and the grid below it does not
    fine = OpticalParams(pupil_size_px=need, camera_size_px=32)
    check_pupil_sampling(c, fine, Imperfections.typical())
    with pytest.raises(PhaseStepError):
        check_pupil_sampling(c, OpticalParams(pupil_size_px=need - 32, camera_size_px=32),
                             Imperfections.typical())
    generate_dataset(path, n_samples=6, draw=strong, **{**KW, "params": fine})
    assert len(open_store(path)) == 6
