"""The separation experiment's bookkeeping (benchmarks/network1_separation.py, issue 17 item 4).

On a mirror the cameras see ``s = P c_exc + c_det``; the experiment scores what a network finds
of the difference ``d = P c_exc - c_det``. These tests pin what its numbers mean.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from napari_reflao.optics import parity_vector

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sep():
    spec = importlib.util.spec_from_file_location(
        "network1_separation", ROOT / "benchmarks" / "network1_separation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def pairs(sep):
    return sep.coefficients("recipe", 400, 123, 28)


def test_a_perfect_network_explains_the_whole_difference(sep, pairs):
    r = sep.analyse(pairs[:, 0], pairs[:, 1], pairs)
    assert r["all"]["exc_mae"] == 0 and r["all"]["diff_mae"] == 0
    assert r["all"]["diff_explained"] == pytest.approx(1.0)


def test_a_network_that_reads_only_the_sum_explains_none_of_it(sep, pairs):
    p = parity_vector(28)
    s = p * pairs[:, 0] + pairs[:, 1]  # all a mirror's stack shows the ideal instrument
    r = sep.analyse(p * s / 2, s / 2, pairs)
    for parity in ("all", "even", "odd"):
        assert r[parity]["diff_explained"] == pytest.approx(0.0, abs=1e-12)
        assert r[parity]["sum_mae"] == pytest.approx(0.0, abs=1e-12)
        assert r[parity]["exc_mae"] == pytest.approx(r[parity]["sum_only_exc_mae"])
    # the sum alone halves nothing: for two independent paths of equal strength it leaves
    # about 1/sqrt(2) of doing nothing's error
    assert 0.6 < r["all"]["exc_mae"] / r["all"]["zero_exc_mae"] < 0.85


def test_the_draws_keep_the_strength_and_differ_in_what_they_should(sep, pairs):
    jit = sep.coefficients("jittered", 400, 123, 28)
    smooth = sep.coefficients("smooth", 400, 123, 28)
    norm = lambda c: np.linalg.norm(c[..., 1:], axis=-1)  # noqa: E731
    np.testing.assert_allclose(norm(jit), norm(pairs))  # same norm per path
    np.testing.assert_allclose(norm(smooth), sep.RMS_RAD, rtol=1e-3)
    assert np.array_equal(np.sign(jit), np.sign(pairs))  # same order and signs
    # the recipe's magnitudes are one discrete set; the jittered ones are not
    assert len(np.unique(np.round(np.abs(pairs[..., 1:]), 9))) <= 27
    assert len(np.unique(np.round(np.abs(jit[..., 1:]), 9))) > 1000
