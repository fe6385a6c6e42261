"""The on-the-fly stream draws over a range, records the draw, and a recipe stream is unchanged."""

from __future__ import annotations

import numpy as np
import torch

from napari_reflao.datasets import Draw, draw_modulations, draw_spectra
from napari_reflao.optics import CameraModel, OpticalParams
from napari_reflao.training import SimulatorSource

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
RANGE = Draw.parse("log-uniform:0.05:0.5", "smooth,tissue", near_zero=0.2)


def test_a_range_stream_renders_the_draws_of_its_seed_and_records_the_draw():
    src = SimulatorSource("detection", 6, params=TINY, camera=CameraModel(), seed=3,
                          val_size=4, draw=RANGE)
    src.setup(torch.device("cpu"), 0, 1)
    images, coeffs = src.render(10, 5)
    expected = draw_modulations("detection", 3, 10, 5, 6, 0.25, 0.3, RANGE)
    np.testing.assert_allclose(coeffs.numpy(), expected, rtol=1e-6, atol=1e-7)
    assert images.shape == (5, 3, 32, 32) and images.dtype == torch.uint8
    assert np.array_equal(src.spectra(10, 5), draw_spectra("detection", 3, 10, 5, 6, draw=RANGE))
    assert src.describe()["draw"] == RANGE.to_plain()
    again = SimulatorSource.from_optical_params(src.optical_params(), "detection", 6, seed=3,
                                                val_size=4)
    assert again.draw == RANGE and again.describe() == src.describe()
    # the evaluation's override: a recorded draw gives way to the one asked for
    other = SimulatorSource.from_optical_params(src.optical_params(), "detection", 6, draw=Draw())
    assert other.draw.is_recipe


def test_a_recipe_stream_describes_itself_as_before_so_its_runs_resume():
    src = SimulatorSource("coupled", 6, params=TINY, seed=1, val_size=4)
    assert "draw" not in src.describe() and "draw" not in src.optical_params()
    assert SimulatorSource.from_optical_params(src.optical_params(), "coupled", 6).draw.is_recipe
