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
