"""deviation_from_parity: a correspondence matrix's distance from an ideal mirror's."""

import numpy as np
import pytest

from napari_reflao.correction import deviation_from_parity
from napari_reflao.optics import parity_vector


def test_an_ideal_inverting_reflector_deviates_by_zero_and_a_zero_matrix_by_one():
    ideal = np.diag(parity_vector(28))
    assert deviation_from_parity(ideal) == 0.0
    assert deviation_from_parity(np.zeros((28, 28))) == pytest.approx(1.0)


def test_piston_is_left_out_and_the_deviation_is_relative():
    m = np.diag(parity_vector(15))
    m[0, 0] = 7.0  # piston: no degree of freedom
    assert deviation_from_parity(m) == 0.0
    identity = np.eye(15)  # no inversion: every odd-m mode of Z2..Z15 off by 2
    odd = int(np.sum(parity_vector(15)[1:] < 0))
    assert deviation_from_parity(identity) == pytest.approx(2 * np.sqrt(odd / 14))


def test_a_matrix_that_is_not_square_is_refused():
    with pytest.raises(ValueError, match=r"\(J, J\)"):
        deviation_from_parity(np.zeros((3, 4)))
