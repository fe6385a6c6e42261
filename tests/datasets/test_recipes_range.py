"""Training over a range: a Draw gives each sample a strength and a spectrum, from (seed, index)."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.datasets import (
    Draw,
    draw_modulation,
    draw_modulations,
    draw_spectra,
    recipe_rms,
)
from napari_reflao.optics.zernike import noll_to_nm

RANGE = Draw.parse("log-uniform:0.05:3", "recipe,smooth,tissue", near_zero=0.15)


def _rms(c: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum(c[..., 1:] ** 2, axis=-1))


def test_the_default_draw_is_the_recipe_every_existing_dataset_was_made_with():
    for kind in ("independent", "coupled", "detection"):
        old = draw_modulations(kind, 7, 3, 20, 28, 0.25)
        assert np.array_equal(draw_modulations(kind, 7, 3, 20, 28, 0.25, draw=Draw()), old)
        assert np.array_equal(draw_modulations(kind, 7, 3, 20, 28, 0.25, draw=None), old)
    rms = _rms(draw_modulations("detection", 7, 0, 50, 28, 0.25)[:, 1])
    np.testing.assert_allclose(rms, recipe_rms(28, 0.25))  # one norm for every sample
    assert Draw().max_rms_rad(28, 0.25) == pytest.approx(recipe_rms(28, 0.25))


def test_a_range_draw_gives_strengths_log_uniform_in_the_range_and_a_share_of_near_zero():
    c = draw_modulations("detection", 11, 0, 4000, 28, draw=RANGE)
    assert np.all(c[:, 0] == 0)  # detection only: the excitation stays flat
    rms = _rms(c[:, 1])
    assert rms.max() <= 3.0 + 1e-9
    near = rms < 0.05  # below the range: only the near-zero share lands here
    assert abs(near.mean() - 0.15 * 0.5) < 0.02  # near-zero RMS is uniform in [0, 0.1)
    log = np.log(rms[rms >= 0.1])  # log-uniform above the near-zero bound
    lo, hi = np.log(0.1), np.log(3.0)
    quartiles = np.percentile(log, [25, 50, 75])
    np.testing.assert_allclose(quartiles, lo + (hi - lo) * np.array([0.25, 0.5, 0.75]), atol=0.1)
    assert Draw.parse("fixed:1.5", "smooth").max_rms_rad() == 1.5
    assert RANGE.max_rms_rad() == 3.0


def test_each_sample_is_a_function_of_seed_and_index_whatever_the_batches():
    whole = draw_modulations("coupled", 5, 0, 30, 28, draw=RANGE)
    parts = np.concatenate([draw_modulations("coupled", 5, s, 10, 28, draw=RANGE)
                            for s in (0, 10, 20)])
    assert np.array_equal(whole, parts)
    assert np.array_equal(whole[17], draw_modulation("coupled", 5, 17, 28, draw=RANGE))
    assert not np.array_equal(whole, draw_modulations("coupled", 6, 0, 30, 28, draw=RANGE))
    names = draw_spectra("coupled", 5, 0, 30, 28, draw=RANGE)
    assert np.array_equal(names, draw_spectra("coupled", 5, 0, 30, 28, draw=RANGE))
    assert np.array_equal(names[10:20], draw_spectra("coupled", 5, 10, 10, 28, draw=RANGE))


def test_coupled_detection_stays_the_excitation_within_the_coupling():
    c = draw_modulations("coupled", 2, 0, 500, 28, coupling=0.3, draw=RANGE)
    exc, det = c[:, 0], c[:, 1]
    nz = np.abs(exc) > 1e-12
    ratio = det[nz] / exc[nz]
    assert ratio.min() >= 0.7 - 1e-12 and ratio.max() <= 1.3 + 1e-12
    assert np.all(det[~nz] == 0)
    names = draw_spectra("coupled", 2, 0, 500, 28, coupling=0.3, draw=RANGE)
    assert np.array_equal(names[:, 0], names[:, 1])  # one sample phase, both passes


def test_the_spectra_are_mixed_and_each_sample_has_the_shape_of_its_spectrum():
    c = draw_modulations("independent", 9, 0, 900, 28, draw=RANGE)
    names = draw_spectra("independent", 9, 0, 900, 28, draw=RANGE)
    for path in (0, 1):
        counts = {s: int(np.sum(names[:, path] == s)) for s in ("recipe", "smooth", "tissue")}
        assert all(200 < v < 400 for v in counts.values()), counts  # about 1/3 each
        recipe = c[names[:, path] == "recipe", path]
        smooth = c[names[:, path] == "smooth", path]
        tissue = c[names[:, path] == "tissue", path]
        assert np.all(recipe[:, 1:3] != 0)  # the recipe keeps tip and tilt
        assert np.all(smooth[:, 1:3] == 0) and np.all(tissue[:, 1:3] == 0)
        # the smooth spectrum falls with radial order; the tissue one is led by Z11
        order = np.array([noll_to_nm(j)[0] for j in range(1, 29)])
        low = np.mean(np.abs(smooth[:, (order == 2)]))
        high = np.mean(np.abs(smooth[:, (order == 6)]))
        assert high < 0.5 * low
        per_mode = np.mean(np.abs(tissue), axis=0)
        assert np.argmax(per_mode) + 1 == 11
    # the two paths of an independent sample are drawn apart
    assert np.mean(names[:, 0] == names[:, 1]) < 0.5


def test_a_draw_is_plain_data_and_the_command_line_words_parse():
    again = Draw.from_plain(RANGE.to_plain())
    assert again == RANGE and Draw.from_plain(None) == Draw()
    assert RANGE.to_plain()["spectra"] == ["recipe", "smooth", "tissue"]
    assert Draw.parse("recipe") == Draw() and Draw().is_recipe and not RANGE.is_recipe
    assert "0.05-3 rad" in str(RANGE) and str(Draw()) == "recipe"
    for bad, match in [
        (lambda: Draw.parse("log-uniform:3:0.05"), "0 < low <= high"),
        (lambda: Draw.parse("log-uniform:0.05"), "LOW:HIGH"),
        (lambda: Draw.parse("uniform:0:1"), "LOW:HIGH"),
        (lambda: Draw.parse("fixed:x"), "radians"),
        (lambda: Draw.parse("recipe", "smooth"), "need a strength range"),
        (lambda: Draw.parse("fixed:1", "turbulence"), "spectra must be"),
        (lambda: Draw.parse("fixed:1", "smooth,smooth"), "not repeat"),
        (lambda: Draw.parse("fixed:1", near_zero=1.0), r"\[0, 1\)"),
        (lambda: Draw(low_rad=1.0), "takes no"),
        (lambda: Draw.from_plain({"strength": "fixed", "colour": 1}), "unknown Draw keys"),
        (lambda: draw_modulations("detection", 0, 0, 1, 3, draw=RANGE), "n_modes >= 4"),
    ]:
        with pytest.raises(ValueError, match=match):
            bad()
