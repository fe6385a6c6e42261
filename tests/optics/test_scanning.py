"""Two-photon scan images of a bead field: the FFT scan equals direct evaluation, its sum is K T."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.optics import (
    BeadField,
    ForwardModel,
    Imperfections,
    OpticalParams,
    bead_image,
    excitation_psf,
    scanned_two_photon_image,
    two_photon_signal,
)
from napari_reflao.optics.metrics import _ideal_two_photon_sum

J = 15
PARAMS = OpticalParams(pupil_size_px=64, camera_size_px=96)


@pytest.fixture(scope="module")
def model() -> ForwardModel:
    return ForwardModel(PARAMS, Imperfections.none(), J)


def aberration(seed: int, rms: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = np.zeros(J)
    c[1:] = rng.normal(size=J - 1)
    return c * rms / np.sqrt(np.sum(c[1:] ** 2))


def test_the_fft_scan_is_the_direct_sum_of_bead_images(model) -> None:
    # odd modes too: a bead's image is the point-reflected PSF, which the orientation must get right
    exc = aberration(1)
    n = PARAMS.pupil_size_px
    sites = np.array([[n - 3, n + 2], [n + 4, n - 5], [n, n], [n + 7, n + 7]])
    beads = np.zeros((2 * n, 2 * n))
    beads[sites[:, 0], sites[:, 1]] = 1.0
    image = scanned_two_photon_image(excitation_psf(model, exc), beads)
    pitch_um = 0.25 * PARAMS.lambda_over_na_um
    beads_um = np.stack([(sites[:, 1] - n) * pitch_um, (sites[:, 0] - n) * pitch_um], axis=1)
    crop = 64
    direct = bead_image(model, exc, beads_um, crop * pitch_um, pitch_um)
    ours = image[n - crop // 2 : n + crop // 2, n - crop // 2 : n + crop // 2]
    assert np.max(np.abs(ours - direct)) < 1e-9 * direct.max()


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_a_frame_sums_to_the_bead_count_times_the_two_photon_signal_of_a_plane(model, seed) -> None:
    exc = aberration(seed, rms=1.0)
    field = BeadField(count=25, seed=seed, margin_um=0.0)
    image = scanned_two_photon_image(excitation_psf(model, exc), field.map(PARAMS))
    t = float(two_photon_signal(model, exc))
    assert t < 0.8  # a real aberration
    assert image.sum() == pytest.approx(25 * t * _ideal_two_photon_sum(PARAMS), rel=1e-10)


def test_the_diffraction_limited_bead_sums_to_the_ideal_sum_and_peaks_at_its_site(model) -> None:
    n = PARAMS.pupil_size_px
    beads = np.zeros((2 * n, 2 * n))
    beads[n + 10, n - 6] = 1.0  # lattice site (x, y) = (-6, +10) pitches
    image = scanned_two_photon_image(excitation_psf(model, None), beads)
    assert image.sum() == pytest.approx(_ideal_two_photon_sum(PARAMS), rel=1e-12)
    # the site lies between pixels (n + 9, n + 10) x (n - 7, n - 6): the four brightest
    top4 = {tuple(int(v) for v in np.unravel_index(i, image.shape))
            for i in np.argsort(image.ravel())[-4:]}
    assert top4 == {(n + 9, n - 7), (n + 9, n - 6), (n + 10, n - 7), (n + 10, n - 6)}


def test_bead_fields_are_seeded_and_keep_their_margin() -> None:
    a, b = BeadField(30, 5, 8.0), BeadField(30, 5, 8.0)
    np.testing.assert_array_equal(a.lattice(PARAMS), b.lattice(PARAMS))
    assert not np.array_equal(a.lattice(PARAMS), BeadField(30, 6, 8.0).lattice(PARAMS))
    pos = a.positions_um(PARAMS)
    half_frame_um = PARAMS.pupil_size_px * 0.25 * PARAMS.lambda_over_na_um
    assert np.all(np.abs(pos) <= half_frame_um - 8.0 + 1e-9)
    assert a.map(PARAMS).sum() == 30
    with pytest.raises(ValueError, match="cannot keep beads"):
        BeadField(3, 0, 30.0).lattice(PARAMS)
    for bad in ({"count": 0}, {"seed": -1}, {"margin_um": float("nan")}):
        with pytest.raises(ValueError):
            BeadField(**bad)
