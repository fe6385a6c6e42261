"""Stores rendered with the fast transforms (issue 29) match the earlier ones to a count.

The transforms changed, not the optics: the float32 intensities agree to ~1e-6 of the peak, so
an 8-bit image can differ from one made before only where an intensity sat on a rounding edge,
by one count.
"""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.datasets import draw_modulations
from napari_reflao.datasets._render import _render_chunk, _render_models
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams, Sample


def _images(kind: str, fast: bool, n: int = 16) -> np.ndarray:
    coeffs = draw_modulations(kind, 11, 0, n, 28, 0.25).astype(np.float32)

    def make() -> ForwardModel:
        return ForwardModel(OpticalParams(), Imperfections.typical(), 28, precision="single")

    models = _render_models(make)
    for m in models:
        m.fast_transforms = fast
    return _render_chunk(models, coeffs, 0, 11, 8, CameraModel(), Sample())


@pytest.mark.parametrize("kind", ["independent", "coupled", "detection"])
def test_images_differ_from_the_earlier_transforms_by_at_most_a_count_on_rare_pixels(kind):
    fast, before = _images(kind, True), _images(kind, False)
    diff = np.abs(fast.astype(np.int16) - before)
    assert diff.max() <= 1
    assert (diff > 0).mean() < 1e-4


def test_render_threads_sharing_one_models_constants_render_what_two_models_do():
    coeffs = draw_modulations("independent", 12, 0, 8, 28, 0.25).astype(np.float32)

    def make() -> ForwardModel:
        return ForwardModel(OpticalParams(), Imperfections.typical(), 28, precision="single")

    shared = _render_models(make)
    assert shared[1]._plan is shared[0]._plan and shared[1]._cache is not shared[0]._cache
    separate = (make(), make())
    for m in separate:
        m.fft_workers = 1
    for _ in range(2):  # a second chunk reuses each model's work buffers
        a = _render_chunk(shared, coeffs, 0, 12, 4, CameraModel(), Sample())
        b = _render_chunk(separate, coeffs, 0, 12, 4, CameraModel(), Sample())
        assert np.array_equal(a, b)
