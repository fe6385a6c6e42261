"""``reflao correct`` with a variance head on its network; ``reflao train-uncertainty``."""

from __future__ import annotations

import json

import pytest
import torch

from napari_reflao.cli import main
from napari_reflao.network import (
    UncertaintyHead,
    build_from_spec,
    penultimate_features,
    save_model,
    save_uncertainty,
    spec_for_preset,
)


@pytest.fixture(scope="module")
def unsure_network3(tmp_path_factory):
    """An untrained network3 whose head says every estimate is 1000x more uncertain than big."""
    path = tmp_path_factory.mktemp("m") / "network3"
    spec = spec_for_preset("network3")
    torch.manual_seed(0)
    model = build_from_spec(spec).eval()
    save_model(model, spec, path)
    f, _ = penultimate_features(model, torch.zeros((1, *spec.input_shape)))
    head = UncertaintyHead(f.shape[1], spec.n_outputs, hidden=4)
    with torch.no_grad():
        head.net[-1].bias.fill_(0.0)  # sigma = scale * 1 rad
        head.net[-1].weight.zero_()
        head.sigma_scale.fill_(1000.0)
    sha = json.loads((path / "model.json").read_text())["weights_sha256"]
    save_uncertainty(head, {"model_weights_sha256": sha, "outputs": ["det"], "n_modes": 28},
                     path)
    return path


def test_correct_leaves_alone_every_mode_its_network_is_unsure_of(unsure_network3, capsys):
    # the network's own estimate and sigma (refinement would replace both where it fits)
    argv = ["correct", "--no-refine", "--guide-star", "--model", str(unsure_network3),
            "--sample-seed", "1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["exc_sigma_rad"][1:] == pytest.approx([1000.0] * 27, rel=1e-5)
    assert out["uncertain_modes"] == list(range(2, 29)) == out["left_alone"]
    assert out["uncertainty_threshold"] == 1.0
    assert out["correction_rad"] == [0.0] * 28  # nothing applied: the SLM stays flat
    for off in (["--no-uncertainty-gate"], ["--uncertainty-threshold", "0"],
                ["--uncertainty-threshold", "none"]):
        assert main([*argv, *off]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["uncertain_modes"] == [] and out["uncertainty_threshold"] is None
        assert any(v != 0 for v in out["correction_rad"])


def test_a_refined_estimate_carries_the_fits_sigma_into_the_gate(unsure_network3, capsys):
    argv = ["correct", "--guide-star", "--model", str(unsure_network3), "--sample-seed", "1",
            "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] and out["refinement"]["reduced_chi2"] <= 2.0
    # the fit saw every mode: its Fisher sigma (mrad) replaces the network's 1000 rad
    assert max(out["exc_sigma_rad"][1:]) < 0.1
    assert out["uncertain_modes"] == []
    assert any(v != 0 for v in out["correction_rad"])


def test_correct_says_which_modes_it_left_alone_as_uncertain(unsure_network3, capsys):
    argv = ["correct", "--no-refine", "--guide-star", "--model", str(unsure_network3),
            "--sample-seed", "1"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "left alone (uncertain: sigma > 1 x |estimate|" in text and "Z28" in text


def test_train_uncertainty_has_help_and_names_its_bounds(capsys):
    assert main(["train-uncertainty", "--help"]) == 0
    assert "--rms-range" in capsys.readouterr().out
    assert main(["train-uncertainty", "--model", "m", "--out", "o", "--samples", "3"]) == 2
    assert "--samples: must be >= 64" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_network3(tmp_path_factory):
    """A tiny untrained network3 on a 32 px pupil and camera (its optics recorded)."""
    from napari_reflao.optics import OpticalParams
    from napari_reflao.training import SimulatorSource

    src = SimulatorSource("detection", 5, scale=0.1,
                          params=OpticalParams(pupil_size_px=32, camera_size_px=32))
    spec = spec_for_preset("network3", n_modes=5, input_shape=src.input_shape,
                           arch_options={"padding": "same", "dense": 16},
                           optical_params=src.optical_params())
    torch.manual_seed(0)
    return save_model(build_from_spec(spec).eval(), spec, tmp_path_factory.mktemp("t") / "m")


def _tiny_uncertainty(model, out):
    return ["train-uncertainty", "--model", str(model), "--out", str(out), "--samples", "64",
            "--calib-samples", "32", "--test-samples", "32", "--steps", "3", "--keep-cache",
            "--rms-range", "0.05", "0.6", "--json"]


def test_train_uncertainty_rerun_on_a_truncated_cache_makes_it_again(tiny_network3, tmp_path,
                                                                     capsys):
    out = tmp_path / "u"
    assert main(_tiny_uncertainty(tiny_network3, out)) == 0
    first = json.loads(capsys.readouterr().out)
    chunk = next((out / "cache").glob("calib-*.npz"))
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])  # a copy cut short
    assert main(_tiny_uncertainty(tiny_network3, out)) == 0
    captured = capsys.readouterr()
    again = json.loads(captured.out)
    said = [line for line in captured.err.splitlines() if chunk.name in line]
    assert len(said) == 1 and "making them again" in said[0], captured.err
    assert again["sigma_scale"] == pytest.approx(first["sigma_scale"])  # the same samples
    # a cache chunk of the wrong shapes (another run's file copied in) is made again too
    other = next((out / "cache").glob("test-*.npz"))
    import numpy as np

    np.savez(other, features=np.zeros((3, 2), np.float16), outputs=np.zeros((3, 5)),
             coeffs=np.zeros((3, 2, 5)))
    assert main(_tiny_uncertainty(tiny_network3, out)) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["sigma_scale"] == pytest.approx(first["sigma_scale"])
    assert other.name in captured.err


def test_train_uncertainty_rerun_on_a_corrupt_cache_identity_starts_the_cache_again(
        tiny_network3, tmp_path, capsys):
    out = tmp_path / "u"
    assert main(_tiny_uncertainty(tiny_network3, out)) == 0
    first = json.loads(capsys.readouterr().out)
    (out / "cache" / "identity.json").write_text("[" * 100000)
    assert main(_tiny_uncertainty(tiny_network3, out)) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["sigma_scale"] == pytest.approx(first["sigma_scale"])
    assert captured.err.count("identity.json") == 1, captured.err


def test_train_uncertainty_files_get_the_umasks_permissions(tiny_network3, tmp_path, capsys):
    import os
    import stat

    old = os.umask(0o022)
    try:
        assert main(_tiny_uncertainty(tiny_network3, tmp_path / "u")) == 0
    finally:
        os.umask(old)
    capsys.readouterr()
    for f in ("uncertainty.safetensors", "uncertainty.json", "uncertainty-report.json",
              "cache/identity.json", *(p.relative_to(tmp_path / "u")
                                       for p in (tmp_path / "u" / "cache").glob("*.npz"))):
        assert stat.S_IMODE(os.stat(tmp_path / "u" / f).st_mode) == 0o644, f


def _network3_with_head(path, n_features=None, edit=None):
    spec = spec_for_preset("network3")
    torch.manual_seed(0)
    model = build_from_spec(spec).eval()
    save_model(model, spec, path)
    f, _ = penultimate_features(model, torch.zeros((1, *spec.input_shape)))
    head = UncertaintyHead(n_features or f.shape[1], spec.n_outputs, hidden=4)
    if edit is not None:
        with torch.no_grad():
            edit(head)
    sha = json.loads((path / "model.json").read_text())["weights_sha256"]
    save_uncertainty(head, {"model_weights_sha256": sha, "outputs": ["det"], "n_modes": 28},
                     path)
    return path


def test_correct_refuses_a_forged_head_of_another_width_in_one_line(tmp_path, capsys):
    path = _network3_with_head(tmp_path / "m", n_features=3077)  # the network's is 3072
    assert main(["correct", "--no-refine", "--guide-star", "--model", str(path),
                 "--sample-seed", "1", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "uncertainty.safetensors" in err
    assert "takes 3077 features" in err and "3072" in err and "internal error" not in err


def test_correct_refuses_a_head_whose_sigmas_would_be_nan(tmp_path, capsys):
    path = _network3_with_head(tmp_path / "m", edit=lambda h: h.feature_std.zero_())
    assert main(["correct", "--no-refine", "--guide-star", "--model", str(path),
                 "--sample-seed", "1", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "feature_std" in err and "NaN" in err
