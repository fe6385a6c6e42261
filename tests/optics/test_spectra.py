"""Sample aberration spectra (napari_reflao.optics.spectra): exact strength, the shape promised."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from napari_reflao.optics import noll_to_nm, parity_vector
from napari_reflao.optics.spectra import SPECTRA, TISSUE_WEIGHTS, sample_aberration, spectrum_std


def _rms(c: np.ndarray) -> float:
    return float(np.sqrt(np.sum(c[1:] ** 2)))  # orthonormal modes: the RMS wavefront


@pytest.mark.parametrize("spectrum", SPECTRA)
@pytest.mark.parametrize("parity", [None, "even", "odd"])
@pytest.mark.parametrize("rms", [0.0, 0.25, 1.5, 3.0])
def test_every_draw_has_exactly_the_rms_wavefront_asked_for(spectrum, parity, rms):
    c = sample_aberration(np.random.default_rng(1), spectrum, rms, 28, parity=parity)
    assert c.shape == (28,) and c[0] == 0.0
    assert _rms(c) == pytest.approx(rms, abs=1e-12)
    p = parity_vector(28)
    if parity == "even":
        assert np.all(c[p < 0] == 0)
    if parity == "odd":
        assert np.all(c[p > 0] == 0)


@pytest.mark.parametrize("spectrum", ["smooth", "tissue"])
def test_smooth_and_tissue_spectra_have_no_tip_or_tilt(spectrum):
    c = np.array([sample_aberration(k, spectrum, 1.0) for k in range(200)])
    assert np.all(c[:, :3] == 0)


def test_the_smooth_spectrum_falls_with_radial_order():
    c = np.array([sample_aberration(k, "smooth", 1.0, 28) for k in range(4000)])
    orders = np.array([noll_to_nm(j)[0] for j in range(1, 29)])
    per_mode = [np.mean(c[:, orders == n] ** 2) for n in range(2, 7)]
    assert all(a > b for a, b in itertools.pairwise(per_mode)), per_mode
    # Noll's Kolmogorov amplitude scaling (n + 1)^(-11/6) per mode, before the RMS is fixed
    std = spectrum_std("smooth", 28)
    assert std[3] / std[21] == pytest.approx((7 / 3) ** (11 / 6))  # Z4 (n = 2) vs Z22 (n = 6)


def test_the_tissue_spectrum_is_mostly_spherical_astigmatism_and_coma():
    c = np.array([sample_aberration(k, "tissue", 1.0, 28) for k in range(2000)])
    dominant = np.array(sorted(TISSUE_WEIGHTS)) - 1
    share = np.sum(c[:, dominant] ** 2) / np.sum(c**2)
    assert share > 0.75
    assert np.mean(c[:, 10] ** 2) == max(np.mean(c[:, j] ** 2) for j in range(28))  # Z11


def test_the_recipe_spectrum_is_a_shuffled_signed_harmonic_sequence():
    c = sample_aberration(3, "recipe", 2.0, 28)
    mags = np.sort(np.abs(c[1:]))[::-1]
    harmonic = 1.0 / np.arange(1, 28)
    assert np.allclose(mags / mags[0], harmonic)


def test_a_seed_gives_the_same_sample_and_other_seeds_differ():
    a = sample_aberration(7, "smooth", 1.0)
    assert np.array_equal(a, sample_aberration(np.random.default_rng(7), "smooth", 1.0))
    assert not np.allclose(a, sample_aberration(8, "smooth", 1.0))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"spectrum": "kolmogorov"}, "spectrum must be one of"),
        ({"rms_rad": -1.0}, "rms_rad must be a finite number"),
        ({"rms_rad": float("nan")}, "rms_rad must be a finite number"),
        ({"n_modes": 3}, "n_modes must be >= 4"),
        ({"parity": "both"}, "parity must be"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, match):
    args = {"rng": 0, "spectrum": "smooth", "rms_rad": 1.0, "n_modes": 28, **kwargs}
    with pytest.raises(ValueError, match=match):
        sample_aberration(args.pop("rng"), args.pop("spectrum"), args.pop("rms_rad"),
                          args.pop("n_modes"), **args)


def test_spectrum_std_is_zero_for_piston_tip_and_tilt():
    for s in ("smooth", "tissue"):
        std = spectrum_std(s, 28)
        assert np.all(std[:3] == 0) and np.all(std[3:] > 0)


@pytest.mark.parametrize("parity", [None, "even", "odd"])
def test_a_concentrated_aberration_holds_most_of_its_rms_in_one_or_two_modes(parity) -> None:
    from napari_reflao.optics.spectra import CONCENTRATED_FRACTION

    for seed in range(20):
        c = sample_aberration(seed, "concentrated", 1.7, parity=parity)
        assert np.sqrt(np.sum(c[1:] ** 2)) == pytest.approx(1.7)
        assert np.all(c[:3] == 0.0)  # no piston, tip or tilt
        power = np.sort(c**2)[::-1] / np.sum(c**2)
        assert power[:2].sum() >= CONCENTRATED_FRACTION - 1e-12
        assert power[2:].sum() <= 1 - CONCENTRATED_FRACTION + 1e-12
    # random which: the dominant mode changes from draw to draw
    tops = {int(np.argmax(np.abs(sample_aberration(s, "concentrated", 1.0)))) for s in range(20)}
    assert len(tops) > 5
