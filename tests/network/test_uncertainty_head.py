"""Variance heads: attached to a frozen network, saved beside it, loaded with it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from napari_reflao.network import (
    ModelFileError,
    UncertaintyHead,
    attach_uncertainty,
    build_from_spec,
    load_model,
    load_uncertainty,
    penultimate_features,
    predict,
    save_model,
    save_uncertainty,
    spec_for_preset,
    uncertainty_head,
)
from napari_reflao.network._files import UNCERTAINTY_METADATA_FILE, UNCERTAINTY_WEIGHTS_FILE

SMALL = (3, 32, 32)


def _spec(preset="network1", arch="paper"):
    opts = {"padding": "same", "dense": 16} if arch == "paper" else {"width": 4, "blocks": [1, 1]}
    return spec_for_preset(preset, n_modes=5, input_shape=SMALL, architecture=arch,
                           arch_options=opts)


def _model(spec, seed=0) -> nn.Module:
    torch.manual_seed(seed)
    return build_from_spec(spec).eval()


def _head(model, spec, seed=1) -> UncertaintyHead:
    torch.manual_seed(seed)
    x = torch.zeros((1, *SMALL))
    f, _ = penultimate_features(model, x)
    head = UncertaintyHead(f.shape[1], spec.n_outputs, hidden=8).eval()
    with torch.no_grad():
        head.sigma_scale.fill_(0.7)
    return head


def _sha(path):
    return json.loads((path / "model.json").read_text())["weights_sha256"]


def _stacks(n=4, seed=2):
    return np.random.default_rng(seed).integers(0, 256, (n, *SMALL), dtype=np.uint8)


@pytest.mark.parametrize("arch", ["paper", "resnet"])
def test_the_penultimate_features_give_exactly_the_networks_output(arch):
    spec = _spec(arch=arch)
    model = _model(spec)
    x = torch.rand((3, *SMALL))
    f, y = penultimate_features(model, x)
    assert f.ndim == 2 and f.shape[0] == 3
    torch.testing.assert_close(y, model(x))


def test_a_model_without_a_head_gives_no_sigma():
    spec = _spec("network3")
    out = predict(_model(spec), spec, _stacks())
    assert out["det_sigma"] is None and out["exc_sigma"] is None


def test_a_head_adds_a_positive_sigma_per_mode_and_changes_no_prediction():
    spec = _spec("network1")
    model = _model(spec)
    before = predict(model, spec, _stacks())
    attach_uncertainty(model, _head(model, spec))
    after = predict(model, spec, _stacks(), batch_size=3)
    for name in ("exc", "det"):
        np.testing.assert_allclose(after[name], before[name], rtol=1e-6, atol=1e-7)
        sig = after[f"{name}_sigma"]
        assert sig.shape == (4, 5) and np.all(sig[:, 1:] > 0)
        np.testing.assert_array_equal(sig[:, 0], 0.0)  # piston, like its prediction
    assert predict(model, spec, _stacks(), uncertainty=False)["exc_sigma"] is None
    attach_uncertainty(model, None)
    assert uncertainty_head(model) is None


def test_a_head_saved_beside_a_model_loads_with_it_and_is_not_part_of_its_weights(tmp_path):
    spec = _spec("network3")
    model = _model(spec)
    path = save_model(model, spec, tmp_path / "m")
    head = _head(model, spec)
    save_uncertainty(head, {"model_weights_sha256": _sha(path), "outputs": ["det"],
                            "n_modes": 5, "calibration": {"coverage_1sigma": 0.68}}, path)
    loaded, spec2 = load_model(path)
    assert uncertainty_head(loaded) is not None
    assert set(loaded.state_dict()) == set(model.state_dict())  # the head lives apart
    attach_uncertainty(model, head)
    want, got = predict(model, spec, _stacks()), predict(loaded, spec2, _stacks())
    np.testing.assert_allclose(got["det_sigma"], want["det_sigma"], rtol=1e-6)
    _, meta = load_uncertainty(path, spec2)
    assert meta["calibration"]["coverage_1sigma"] == 0.68
    assert meta["sigma_scale"] == pytest.approx([0.7] * 5)
    # the mean network saved again (e.g. fine-tuned) carries no head
    again = save_model(loaded, spec2, tmp_path / "again")
    assert not (again / UNCERTAINTY_METADATA_FILE).exists()
    assert uncertainty_head(load_model(again)[0]) is None
    # a single weights file is the mean network alone
    assert uncertainty_head(load_model(path / "model.safetensors")[0]) is None


def test_a_tampered_head_is_refused_and_a_stale_one_is_left_off(tmp_path):
    spec = _spec("network3")
    model = _model(spec)
    path = save_model(model, spec, tmp_path / "m")
    meta = {"model_weights_sha256": "0" * 64, "outputs": ["det"], "n_modes": 5}
    save_uncertainty(_head(model, spec), meta, path)
    # a head of other weights (the model was retrained and copied over): no sigmas, a warning
    with pytest.warns(UserWarning, match="another network's residuals"):
        stale, _ = load_model(path)
    assert uncertainty_head(stale) is None
    with pytest.raises(ModelFileError, match="another network's residuals"):
        load_uncertainty(path, spec, model_weights_sha256=_sha(path))
    save_uncertainty(_head(model, spec), {**meta, "model_weights_sha256": _sha(path)}, path)
    load_model(path)
    w = path / UNCERTAINTY_WEIGHTS_FILE
    w.write_bytes(w.read_bytes()[:-8])
    with pytest.raises(ModelFileError, match="SHA-256"):
        load_model(path)
    other = _spec("network1")
    save_uncertainty(_head(_model(other), other),
                     {**meta, "model_weights_sha256": _sha(path), "outputs": ["exc", "det"]},
                     path)
    with pytest.raises(ModelFileError, match="outputs"):
        load_model(path)
