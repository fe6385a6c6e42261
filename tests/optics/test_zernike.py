import numpy as np
import pytest

from napari_reflao.optics import (
    fit_coefficients,
    nm_to_noll,
    noll_to_nm,
    parity,
    parity_vector,
    phase_map,
    pupil_coordinates,
    pupil_disk,
    zernike_basis,
)


def test_noll_indices_follow_noll_1976():
    expected = {
        1: (0, 0),
        2: (1, 1),
        3: (1, -1),
        4: (2, 0),
        5: (2, -2),
        6: (2, 2),
        7: (3, -1),
        8: (3, 1),
        9: (3, -3),
        10: (3, 3),
        11: (4, 0),
        12: (4, 2),
        13: (4, -2),
        14: (4, 4),
        15: (4, -4),
        22: (6, 0),
        28: (6, 6),
    }
    for j, nm in expected.items():
        assert noll_to_nm(j) == nm


def test_even_noll_index_is_cosine_odd_is_sine():
    for j in range(2, 67):
        n, m = noll_to_nm(j)
        if m != 0:
            assert (m > 0) == (j % 2 == 0), j
        assert nm_to_noll(n, m) == j


def test_each_order_holds_every_mode_once():
    seen = {noll_to_nm(j) for j in range(1, 67)}
    assert len(seen) == 66
    for n in range(11):
        for m in range(-n, n + 1, 2):
            assert (n, m) in seen


@pytest.mark.parametrize("bad", [0, -3, 1.5, True])
def test_noll_index_below_one_is_refused(bad):
    with pytest.raises(ValueError, match="Noll index"):
        noll_to_nm(bad)


def test_modes_are_orthonormal_over_the_unit_disk():
    basis = zernike_basis(66, 256)
    mask = pupil_disk(256)
    a = basis[:, mask]
    gram = a @ a.T / mask.sum()
    assert np.allclose(np.diag(gram), 1.0, atol=0.02)
    off = gram - np.diag(np.diag(gram))
    assert np.abs(off).max() < 0.02


def test_modes_vanish_outside_the_pupil():
    basis = zernike_basis(28, 64)
    assert np.all(basis[:, ~pupil_disk(64)] == 0.0)


def test_inversion_parity_is_minus_one_to_the_m():
    basis = zernike_basis(28, 128)
    for j in range(1, 29):
        flipped = basis[j - 1][::-1, ::-1]
        assert np.allclose(flipped, parity(j) * basis[j - 1], atol=1e-12), j
    assert list(np.flatnonzero(parity_vector(28) < 0) + 1) == [2, 3, 7, 8, 9, 10, *range(16, 22)]


def test_tilt_is_a_linear_ramp_with_unit_rms():
    x, y = pupil_coordinates(128)
    z2 = zernike_basis(3, 128)[1]
    mask = pupil_disk(128)
    assert np.allclose(z2[mask], 2 * x[mask])  # Z2 = 2 rho cos(theta) = 2 x
    assert np.allclose(zernike_basis(3, 128)[2][mask], 2 * y[mask])


def test_phase_map_and_fit_are_inverse():
    rng = np.random.default_rng(1)
    c = rng.normal(size=28)
    c[0] = 0
    phi = phase_map(c, 128)
    assert np.allclose(fit_coefficients(phi, 28), c, atol=1e-10)
    batch = phase_map(np.stack([c, 2 * c]), 128)
    assert batch.shape == (2, 128, 128)
    assert np.allclose(batch[1], 2 * phi)


def test_nan_coefficients_are_refused():
    with pytest.raises(ValueError, match="NaN or inf"):
        phase_map(np.array([0.0, np.nan]), 32)


def test_the_pupil_to_slm_map_undoes_a_rotation_and_a_shift_in_closed_form():
    """A pattern reaches the pupil through the registration; the map draws what cancels it."""
    from napari_reflao.optics.pupil import Registration
    from napari_reflao.optics.zernike import pupil_to_slm_matrix

    np.testing.assert_allclose(pupil_to_slm_matrix(Registration(), 15),
                               np.diag([0.0] + [1.0] * 14), atol=1e-9)
    # a rotation by a on the pupil: an m = 2 pair is drawn rotated by -2a, Z4 and Z11 stay
    a = np.deg2rad(10.0)
    k = pupil_to_slm_matrix(Registration(rotation_deg=10.0), 15)
    np.testing.assert_allclose(k[4:6, 5], [-np.sin(2 * a), np.cos(2 * a)], atol=1e-9)
    for j in (4, 11):
        assert k[j - 1, j - 1] == pytest.approx(1.0, abs=1e-9)
    # a shift s and a magnification 1/scale (pattern inside its circle, no rim): defocus Z4
    # drawn at u = (rho - s) / scale needs scale^2 Z4 and tilts 2 sqrt(3) scale s
    sx, sy, sc = 0.05, -0.03, 1.2
    k = pupil_to_slm_matrix(Registration(shift_x=sx, shift_y=sy, scale=sc), 15)
    want = np.zeros(15)
    want[1], want[2], want[3] = 2 * np.sqrt(3) * sc * sx, 2 * np.sqrt(3) * sc * sy, sc**2
    np.testing.assert_allclose(k[:, 3], want, atol=1e-9)
