"""Post-hoc variance heads: trained by Gaussian NLL, calibrated, their coverage measured."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from napari_reflao.network import (
    load_model,
    predict,
    save_model,
    spec_for_preset,
    uncertainty_head,
)
from napari_reflao.optics import OpticalParams
from napari_reflao.training import SimulatorSource
from napari_reflao.training._uncertainty import (
    COVERAGE_1SIGMA,
    UncertaintyConfig,
    _fit_head,
    coverage_report,
    fit_scale,
    train_uncertainty,
)

J = 5


def _spec():
    return spec_for_preset("network3", n_modes=J, input_shape=(3, 32, 32))


def _synthetic(n, seed):
    """Errors whose true sigma grows with feature 0 and with the predicted size (known)."""
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n, 6)).astype(np.float32)
    outputs = rng.normal(0, 0.5, (n, J)).astype(np.float32)
    sigma = 0.02 * np.exp(0.8 * features[:, :1]) + 0.1 * np.abs(outputs)
    err = rng.normal(size=(n, J)) * sigma
    coeffs = np.zeros((n, 2, J), np.float32)
    coeffs[:, 1] = outputs + err
    coeffs[:, :, 0] = 0
    return {"features": features, "outputs": outputs, "coeffs": coeffs}, sigma


def test_with_the_true_sigma_68_percent_of_errors_fall_within_one_sigma():
    spec = _spec()
    data, sigma = _synthetic(20000, 0)
    err = data["coeffs"][:, 1] - data["outputs"]
    strength = np.sqrt(np.sum(data["coeffs"][:, 1, 1:] ** 2, axis=1))
    rep = coverage_report(err, sigma, strength, spec, bins=(0.0, 0.8, 1.2, 10.0))
    assert rep["coverage_1sigma"] == pytest.approx(COVERAGE_1SIGMA, abs=0.01)
    assert rep["coverage_2sigma"] == pytest.approx(0.9545, abs=0.01)
    for b in rep["per_bin"]:
        assert b["coverage_1sigma"] == pytest.approx(COVERAGE_1SIGMA, abs=0.03)
    assert rep["nll"] < rep["nll_constant_sigma"]  # knowing the sigma beats a constant
    assert rep["per_mode"]["det"][0] is None  # piston carries nothing


def test_the_temperature_rescales_a_sigma_twice_too_large():
    rng = np.random.default_rng(1)
    sigma = rng.uniform(0.01, 1, 50000)
    err = rng.normal(size=sigma.size) * sigma
    assert fit_scale(err, 2 * sigma) == pytest.approx(0.5, rel=0.03)
    assert np.mean(np.abs(err) <= 0.5 * fit_scale(err, 2 * sigma) * 2 * sigma) < 0.5


def test_a_head_trained_by_nll_learns_a_known_variance_and_is_calibrated():
    spec = _spec()
    train, _ = _synthetic(8000, 2)
    calib, _ = _synthetic(2000, 3)
    test, true_sigma = _synthetic(4000, 4)
    cfg = UncertaintyConfig(steps=600, batch_size=256, lr=3e-3, hidden=32, seed=0)
    head, history = _fit_head(train, calib, spec, cfg, None)
    assert history[-1]["calib_nll"] < history[0]["calib_nll"]
    with torch.no_grad():
        sig = head.sigma(head(torch.as_tensor(test["features"]),
                              torch.as_tensor(test["outputs"]))).numpy()
    err = test["coeffs"][:, 1] - test["outputs"]
    # the head's sigma follows the true one (log-ratio within ~25 % on most samples)
    ratio = np.log(sig[:, 1:] / true_sigma[:, 1:])
    assert np.median(np.abs(ratio)) < 0.25
    strength = np.sqrt(np.sum(test["coeffs"][:, 1, 1:] ** 2, axis=1))
    rep = coverage_report(err, sig, strength, spec, bins=(0.0, 0.8, 1.2, 10.0))
    assert rep["coverage_1sigma"] == pytest.approx(COVERAGE_1SIGMA, abs=0.04)
    assert rep["nll"] < rep["nll_constant_sigma"] - 0.2


def test_train_uncertainty_writes_a_head_that_load_model_attaches_and_resumes(tmp_path,
                                                                              monkeypatch):
    tiny = OpticalParams(pupil_size_px=32, camera_size_px=32)
    src = SimulatorSource("detection", J, scale=0.1, params=tiny)
    spec = spec_for_preset("network3", n_modes=J, input_shape=src.input_shape,
                           arch_options={"padding": "same", "dense": 16},
                           optical_params=src.optical_params())
    torch.manual_seed(0)
    from napari_reflao.network import build_from_spec

    path = save_model(build_from_spec(spec).eval(), spec, tmp_path / "model")
    cfg = UncertaintyConfig(n_train=96, n_calib=64, n_test=64, chunk=32, steps=30,
                            rms_range_rad=(0.05, 0.6), hidden=8)
    res = train_uncertainty(path, tmp_path / "out", cfg, attach=True, keep_cache=True,
                            figure=tmp_path / "fig.png")
    rep = json.loads((tmp_path / "out" / "uncertainty-report.json").read_text())
    assert 0 < rep["coverage_1sigma"] < 1
    assert rep["sigma_scale"][0] == 1.0  # piston: no error to calibrate
    assert all(math.isfinite(v) and v > 0 for v in rep["sigma_scale"])
    assert len(rep["per_bin"]) == 7 and (tmp_path / "fig.png").stat().st_size > 10_000
    assert res.meta["training"]["wall_time_s"]["total"] > 0
    model, spec2 = load_model(path)
    assert uncertainty_head(model) is not None
    out = predict(model, spec2, np.zeros((2, *spec2.input_shape), np.uint8))
    assert out["det_sigma"].shape == (2, J) and out["exc_sigma"] is None

    # a second run over the same folder renders nothing: every chunk is cached
    import napari_reflao.training._uncertainty as mod

    def no_render(*a, **k):
        raise AssertionError("rendered again")

    monkeypatch.setattr(mod, "_Renderer", no_render)
    again = train_uncertainty(path, tmp_path / "out", cfg, keep_cache=True)
    assert again.report["sigma_scale"] == pytest.approx(rep["sigma_scale"])
    with pytest.raises(ValueError, match="another model or configuration"):
        train_uncertainty(path, tmp_path / "out",
                          UncertaintyConfig(n_train=96, n_calib=64, n_test=64, chunk=32,
                                            steps=30, rms_range_rad=(0.05, 0.6), seed=5))


def test_a_sample_too_strong_for_the_pupil_grid_is_rendered_weaker_and_recorded_so():
    from napari_reflao.training._uncertainty import _Renderer, strength_rad

    tiny = OpticalParams(pupil_size_px=32, camera_size_px=32)
    src = SimulatorSource("coupled", J, scale=0.1, params=tiny)
    spec = spec_for_preset("network2", n_modes=J, input_shape=src.input_shape,
                           optical_params=src.optical_params())
    cfg = UncertaintyConfig(rms_range_rad=(6.0, 6.0))  # far beyond what 32 px can sample
    images, coeffs = _Renderer(spec, cfg, seed=3).render(0, 4)
    assert images.shape[0] == 4 and coeffs.shape == (4, 2, J)
    assert np.all(strength_rad(coeffs, spec) < 6.0)  # the truth is what was rendered
