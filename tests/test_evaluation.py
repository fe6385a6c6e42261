"""Evaluation (napari_reflao.evaluation): per-sample MAE vs random pairing, per mode and parity."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest

from napari_reflao.evaluation import evaluate_predictions, random_derangement
from napari_reflao.figures import histogram_figure
from napari_reflao.optics.zernike import parity


def _targets(n: int = 50, j: int = 10, seed: int = 0) -> np.ndarray:
    t = np.random.default_rng(seed).normal(size=(n, 2, j))
    t[:, :, 0] = 0.0
    return t


def test_perfect_predictions_have_zero_error_and_random_pairing_does_not():
    t = _targets()
    report = evaluate_predictions({"exc": t[:, 0], "det": t[:, 1]}, t)
    for p in (report.exc, report.det):
        np.testing.assert_array_equal(p.mae, 0.0)
        assert p.random_pairing_mae.min() > 0  # nobody is paired with their own target
        assert p.random_pairing_mae.mean() == pytest.approx(2 / np.sqrt(np.pi), rel=0.15)


def test_the_per_sample_mae_averages_modes_2_to_j_in_radians():
    t = np.zeros((2, 2, 5))
    pred = np.zeros((2, 5))
    pred[0, 1:] = [0.4, 0.0, 0.0, 0.0]  # 0.4 rad on tip for sample 0
    pred[:, 0] = 9.0  # piston is not a degree of freedom: ignored
    report = evaluate_predictions({"exc": None, "det": pred}, t)
    assert report.exc is None
    np.testing.assert_allclose(report.det.mae, [0.1, 0.0])
    np.testing.assert_allclose(report.det.mae_per_mode, [0.0, 0.2, 0.0, 0.0, 0.0])


def test_errors_are_split_by_inversion_parity():
    j = 15
    t = _targets(20, j)
    pred = t[:, 1].copy()
    even = [k for k in range(2, j + 1) if parity(k) == 1]  # 4, 5, 6, 11..15
    pred[:, [k - 1 for k in even]] += 0.5  # error on the modes a mirror doubles
    report = evaluate_predictions({"exc": None, "det": pred}, t)
    assert report.det.mae_even == pytest.approx(0.5)
    assert report.det.mae_odd == pytest.approx(0.0)
    assert report.det.mae.mean() == pytest.approx(0.5 * len(even) / (j - 1))


def test_a_random_derangement_pairs_every_sample_with_another():
    for n in (2, 3, 10, 101):
        perm = random_derangement(n, seed=n)
        assert sorted(perm) == list(range(n)) and np.all(perm != np.arange(n))
    with pytest.raises(ValueError, match="at least 2"):
        random_derangement(1)


def test_the_json_summary_has_flat_headline_keys_and_nulls_for_missing_paths():
    t = _targets(8, 6)
    d = evaluate_predictions({"exc": None, "det": t[:, 1] + 0.1}, t).to_dict()
    for key in ("n_samples", "mae_exc", "mae_det", "random_pairing_mae_exc",
                "random_pairing_mae_det", "mae_even_det", "mae_odd_det", "mae_even_exc"):
        assert key in d
    assert d["n_samples"] == 8 and d["mae_exc"] is None and d["random_pairing_mae_exc"] is None
    assert d["mae_det"] == pytest.approx(0.1)
    assert len(d["mae_per_mode_det"]) == 6 and d["mae_per_mode_det"][0] == 0.0


def test_predictions_must_match_the_targets():
    t = _targets(4, 6)
    with pytest.raises(ValueError, match=r"predicted\['det'\] has shape \(4, 5\)"):
        evaluate_predictions({"det": np.zeros((4, 5))}, t)
    with pytest.raises(ValueError, match="no predictions"):
        evaluate_predictions({"exc": None, "det": None}, t)


def test_the_histogram_figure_is_written_without_touching_pyplot(tmp_path):
    backend = matplotlib.get_backend()
    t = _targets(30, 6)
    report = evaluate_predictions({"exc": t[:, 0] * 0.9, "det": t[:, 1] * 0.5}, t)
    fig = histogram_figure(report, tmp_path / "h.png")
    assert (tmp_path / "h.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 2
    assert matplotlib.get_backend() == backend
