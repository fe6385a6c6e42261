import math

import numpy as np
import pytest

from napari_reflao.datasets import (
    DATASET_KINDS,
    draw_modulation,
    draw_modulations,
    recipe_coefficients,
    recipe_rms,
)

HARMONIC_28 = 1.5 * np.pi / np.arange(1, 28)


def test_recipe_is_a_signed_permutation_of_the_harmonic_sequence():
    rng = np.random.default_rng(1)
    for scale in (1.0, 0.25):
        c = recipe_coefficients(rng, 28, scale)
        assert c.shape == (28,)
        assert c[0] == 0.0  # piston
        np.testing.assert_allclose(np.sort(np.abs(c[1:])), np.sort(HARMONIC_28 * scale))


def test_recipe_shuffles_modes_and_balances_signs():
    rng = np.random.default_rng(2)
    draws = np.array([recipe_coefficients(rng) for _ in range(2000)])
    positive = (draws[:, 1:] > 0).mean()
    assert abs(positive - 0.5) < 0.02
    assert np.all(np.abs((draws[:, 1:] > 0).mean(axis=0) - 0.5) < 0.06)  # per mode too
    # the largest element (1.5 pi) lands on every mode, roughly uniformly
    where_largest = np.argmax(np.abs(draws), axis=1)
    counts = np.bincount(where_largest, minlength=28)
    assert counts[0] == 0
    assert counts[1:].min() > 0.5 * 2000 / 27


def test_literal_recipe_has_rms_5_98_rad():
    # RMS-normalised Zernikes: RMS wavefront = sqrt(sum_j>=2 c_j^2), the same for every draw
    expected = math.sqrt(sum((1.5 * math.pi / n) ** 2 for n in range(1, 28)))
    assert expected == pytest.approx(5.976, abs=1e-3)
    assert recipe_rms(28, 1.0) == pytest.approx(expected)
    assert recipe_rms(28, 0.5) == pytest.approx(expected / 2)
    rng = np.random.default_rng(3)
    for _ in range(5):
        assert np.linalg.norm(recipe_coefficients(rng)) == pytest.approx(expected)


def test_recipe_accepts_a_seed_and_other_mode_counts():
    np.testing.assert_array_equal(recipe_coefficients(7, 66), recipe_coefficients(7, 66))
    c = recipe_coefficients(7, 66)
    np.testing.assert_allclose(np.sort(np.abs(c[1:])), np.sort(1.5 * np.pi / np.arange(1, 66)))
    assert recipe_coefficients(0, 2)[1] in (1.5 * np.pi, -1.5 * np.pi)


def test_recipe_over_a_subset_of_modes_leaves_the_others_zero():
    from napari_reflao.optics import parity_vector

    even = [j for j in range(2, 29) if parity_vector(28)[j - 1] > 0]
    c = recipe_coefficients(5, 28, 0.25, modes=even)
    assert np.count_nonzero(c) == len(even) == 15  # m = 0, 2, 4, 6 up to Z28
    assert set(np.flatnonzero(c) + 1) == set(even)
    np.testing.assert_allclose(np.sort(np.abs(c[np.array(even) - 1])),
                               np.sort(0.25 * 1.5 * np.pi / np.arange(1, 16)))
    # all modes named explicitly: the same draw as the default (datasets stay reproducible)
    np.testing.assert_array_equal(recipe_coefficients(5, 28, modes=range(2, 29)),
                                  recipe_coefficients(5, 28))
    for bad in ([1, 4], [4, 4], [29], []):
        with pytest.raises(ValueError, match="modes must be distinct Noll indices"):
            recipe_coefficients(5, 28, modes=bad)


def test_sample_depends_only_on_seed_and_index():
    for kind in DATASET_KINDS:
        a = draw_modulation(kind, 11, 42)
        b = draw_modulation(kind, 11, 42)
        np.testing.assert_array_equal(a, b)
        assert a.shape == (2, 28)
        assert not np.array_equal(a, draw_modulation(kind, 11, 43))
        assert not np.array_equal(a, draw_modulation(kind, 12, 42))


def test_batches_are_independent_of_their_boundaries():
    for kind in DATASET_KINDS:
        whole = draw_modulations(kind, 5, 0, 10)
        tail = draw_modulations(kind, 5, 5, 5)
        assert whole.shape == (10, 2, 28)
        np.testing.assert_array_equal(whole[5:], tail)
        np.testing.assert_array_equal(whole[3], draw_modulation(kind, 5, 3))
    assert draw_modulations("independent", 5, 0, 0, n_modes=15).shape == (0, 2, 15)


def test_independent_kind_draws_two_recipe_vectors():
    m = draw_modulations("independent", 3, 0, 200)
    for row in m.reshape(-1, 28):
        np.testing.assert_allclose(np.sort(np.abs(row[1:])), np.sort(HARMONIC_28))
    assert np.all(m[:, :, 0] == 0.0)
    # excitation and detection are not the same permutation
    assert np.mean(np.abs(m[:, 0]).argmax(axis=1) == np.abs(m[:, 1]).argmax(axis=1)) < 0.15


def test_coupled_detection_varies_by_at_most_30_percent():
    m = draw_modulations("coupled", 4, 0, 500)
    exc, det = m[:, 0, 1:], m[:, 1, 1:]
    harmonic = np.tile(np.sort(HARMONIC_28), (500, 1))
    np.testing.assert_allclose(np.sort(np.abs(exc), axis=1), harmonic)
    ratio = det / exc
    assert ratio.min() >= 0.7 and ratio.max() <= 1.3
    assert ratio.min() < 0.71 and ratio.max() > 1.29  # the whole range is used
    assert abs(ratio.mean() - 1.0) < 0.01
    assert np.all(m[:, :, 0] == 0.0)
    tight = draw_modulations("coupled", 4, 0, 50, coupling=0.0)
    np.testing.assert_array_equal(tight[:, 0], tight[:, 1])
    loose = draw_modulation("coupled", 4, 0, coupling=0.9)
    r = loose[1, 1:] / loose[0, 1:]
    assert r.min() >= 0.1 and r.max() <= 1.9


def test_detection_kind_has_zero_excitation():
    m = draw_modulations("detection", 9, 0, 100, scale=0.3)
    assert np.all(m[:, 0] == 0.0)
    for row in m[:, 1]:
        np.testing.assert_allclose(np.sort(np.abs(row[1:])), np.sort(HARMONIC_28 * 0.3))


def test_scale_multiplies_the_same_draw():
    a = draw_modulation("independent", 8, 2, scale=1.0)
    b = draw_modulation("independent", 8, 2, scale=0.4)
    np.testing.assert_allclose(b, 0.4 * a)
    assert np.all(draw_modulation("independent", 8, 2, scale=0.0) == 0.0)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"kind": "paired"}, ["'paired'", "independent", "coupled", "detection"]),
        ({"n_modes": 1}, ["n_modes", ">= 2"]),
        ({"n_modes": 2.0}, ["n_modes"]),
        ({"scale": -0.1}, ["scale", ">= 0"]),
        ({"scale": float("nan")}, ["scale", "finite"]),
        ({"scale": float("inf")}, ["scale", "finite"]),
        ({"coupling": 1.0}, ["coupling", "[0, 1)"]),
        ({"coupling": -0.1}, ["coupling", "[0, 1)"]),
        ({"coupling": float("nan")}, ["coupling", "[0, 1)"]),
        ({"index": -1}, ["index", ">= 0"]),
        ({"seed": -3}, ["seed", ">= 0"]),
    ],
)
def test_bad_arguments_name_the_argument_and_its_limit(kwargs, words):
    args = {"kind": "coupled", "seed": 1, "index": 0, **kwargs}
    with pytest.raises(ValueError) as err:
        draw_modulation(**args)
    for w in words:
        assert w in str(err.value)


def test_bad_batch_and_recipe_arguments_raise():
    with pytest.raises(ValueError, match="count"):
        draw_modulations("coupled", 1, 0, -1)
    with pytest.raises(ValueError, match="start"):
        draw_modulations("coupled", 1, -2, 3)
    with pytest.raises(ValueError, match="'nope'"):
        draw_modulations("nope", 1, 0, 3)
    with pytest.raises(ValueError, match="n_modes"):
        recipe_coefficients(np.random.default_rng(0), n_modes=0)
    with pytest.raises(ValueError, match="scale"):
        recipe_coefficients(np.random.default_rng(0), scale=float("nan"))
    with pytest.raises(ValueError, match="scale"):
        recipe_rms(28, -1.0)
