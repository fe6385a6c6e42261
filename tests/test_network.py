"""The networks and their model files (napari_reflao.network)."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from napari_reflao.datasets import DATASET_KINDS
from napari_reflao.network import (
    ARCHITECTURES,
    PRESETS,
    ModelFileError,
    ModelSpec,
    PaperCNN,
    build_from_spec,
    build_model,
    load_model,
    predict,
    resolve_model_path,
    save_model,
    spec_for_preset,
)
from napari_reflao.network.spec import ARCHITECTURE_NAMES, PRESET_KINDS

SMALL = (3, 32, 32)


def _small_spec(preset: str = "network1", n_modes: int = 5, **kw) -> ModelSpec:
    kw.setdefault("arch_options", {"padding": "same", "dense": 16})
    return spec_for_preset(preset, n_modes=n_modes, input_shape=SMALL, **kw)


def _trained_looking(spec: ModelSpec, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    model = build_from_spec(spec)
    with torch.no_grad():  # non-default batch-norm statistics, so a round trip must carry them
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
                m.num_batches_tracked.fill_(7)
    return model.eval()


# ----------------------------------------------------------------------------- architecture
def test_paper_cnn_has_the_papers_layer_sequence_and_output_size():
    model = build_model("paper", 2 * 28)
    layers = [*model.features, *model.head]
    kinds = [type(m).__name__ for m in layers]
    assert kinds == [
        "Conv2d", "BatchNorm2d", "ReLU",
        "Conv2d", "BatchNorm2d", "ReLU",
        "Conv2d", "ReLU", "MaxPool2d",
        "Conv2d", "ReLU", "MaxPool2d",
        "Flatten", "Linear", "Sigmoid", "Dropout", "Linear",
    ]
    convs = [m for m in layers if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (3, 64, (11, 11), (4, 4)),
        (64, 64, (5, 5), (2, 2)),
        (64, 128, (3, 3), (1, 1)),
        (128, 192, (3, 3), (1, 1)),
    ]
    pools = [m for m in layers if isinstance(m, nn.MaxPool2d)]
    assert [p.kernel_size for p in pools] == [2, 2]
    dense, out = [m for m in layers if isinstance(m, nn.Linear)]
    # valid padding: 192 -> 46 -> 21 -> 19 -> 9 -> 7 -> 3, so 192 * 3 * 3 features
    assert (dense.in_features, dense.out_features) == (192 * 3 * 3, 3072)
    assert [m.p for m in layers if isinstance(m, nn.Dropout)] == [0.3]
    assert (out.in_features, out.out_features) == (3072, 56)
    model.eval()
    x = torch.rand(2, 3, 192, 192)
    assert model(x).shape == (2, 56)


def test_presets_follow_the_three_networks_of_the_paper():
    assert {n: (p.kind, p.outputs) for n, p in PRESETS.items()} == {
        "network1": ("independent", ("exc", "det")),
        "network2": ("coupled", ("exc", "det")),
        "network3": ("detection", ("det",)),
    }
    assert spec_for_preset("network1").n_outputs == 56  # (Z1..Z28 exc, Z1..Z28 det)
    assert spec_for_preset("network3").n_outputs == 28
    with pytest.raises(ValueError, match="preset 'network3' is kind 'detection'"):
        ModelSpec("paper", "coupled", 28, ("det",), preset="network3")


def test_the_presets_and_specs_are_readable_without_torch():
    code = (
        "import sys\n"
        "from napari_reflao.network.spec import PRESET_KINDS, PRESETS, spec_for_preset\n"
        "assert tuple(PRESETS) == ('network1', 'network2', 'network3'), PRESETS\n"
        "assert PRESET_KINDS['network3'] == 'detection'\n"
        "assert spec_for_preset('network2').n_outputs == 56\n"
        "assert 'torch' not in sys.modules, 'napari_reflao.network.spec imported torch'\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert run.returncode == 0, run.stderr


def test_preset_kinds_are_dataset_kinds_and_architecture_names_are_the_modules():
    assert PRESET_KINDS == {n: p.kind for n, p in PRESETS.items()}
    assert set(PRESET_KINDS.values()) <= set(DATASET_KINDS)
    assert tuple(ARCHITECTURES) == ARCHITECTURE_NAMES


def test_every_public_name_of_the_network_face_resolves():
    import napari_reflao.network as network

    assert all(getattr(network, name) is not None for name in network.__all__)
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        _ = network.nope


def test_same_padding_keeps_small_images_usable_and_valid_padding_says_why_not():
    assert PaperCNN(10, padding="same").feature_shape == (192, 6, 6)
    assert PaperCNN(10, SMALL, padding="same").feature_shape == (192, 1, 1)
    with pytest.raises(ValueError, match="at least 99x99"):
        PaperCNN(10, SMALL)


def test_a_resnet_is_selectable_by_name():
    model = build_model("resnet", 10, SMALL, width=8, blocks=(1, 1))
    model.eval()
    assert model(torch.rand(3, *SMALL)).shape == (3, 10)
    assert sum(isinstance(m, nn.Conv2d) for m in model.modules()) > 4
    with pytest.raises(ValueError, match="unknown architecture 'vgg'"):
        build_model("vgg", 10)
    with pytest.raises(ValueError, match="bad options"):
        build_model("paper", 10, depth=3)


# ----------------------------------------------------------------------------- model files
def test_a_model_file_round_trips_bit_exactly(tmp_path):
    spec = _small_spec(optical_params={"optics": {"params": {"na": 0.8}}}, metrics={"val": 0.1})
    model = _trained_looking(spec)
    path = save_model(model, spec, tmp_path / "m")
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "model.safetensors"]
    loaded, spec2 = load_model(path)
    assert spec2 == spec
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    x = np.random.default_rng(0).integers(0, 256, (4, *SMALL), dtype=np.uint8)
    p1, p2 = predict(model, spec, x), predict(loaded, spec2, x)
    np.testing.assert_array_equal(p1["exc"], p2["exc"])
    np.testing.assert_array_equal(p1["det"], p2["det"])
    # saving again replaces the directory as a whole
    save_model(_trained_looking(spec, seed=1), spec, path)
    assert not torch.equal(load_model(path)[0].state_dict()["head.4.weight"], b["head.4.weight"])


def test_the_weights_file_alone_is_self_describing(tmp_path):
    spec = _small_spec("network3")
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    _, spec2 = load_model(path / "model.safetensors")
    assert spec2 == spec


@pytest.mark.parametrize(
    ("expect", "message"),
    [
        ({"n_modes": 28}, "n_modes=5, expected 28"),
        ({"kind": "coupled"}, "kind='independent', expected 'coupled'"),
        ({"architecture": "resnet"}, "architecture='paper', expected 'resnet'"),
        ({"input_shape": (3, 192, 192)}, r"input shape \(3, 32, 32\), expected"),
    ],
)
def test_loading_refuses_a_model_other_than_expected(tmp_path, expect, message):
    spec = _small_spec()
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    with pytest.raises(ModelFileError, match=message):
        load_model(path, **expect)


def _rewrite_metadata(path, **changes):
    """Edit model.json *and* the copy in the weights header consistently (a deliberate forgery
    that keeps the weights' hash valid is impossible, so rebuild the header too)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    from napari_reflao._util import sha256_file as _sha256

    meta = json.loads((path / "model.json").read_text())
    meta.update(changes)
    meta.pop("weights_sha256")
    with safe_open(str(path / "model.safetensors"), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(path / "model.safetensors"),
              metadata={"napari_reflao.model": json.dumps(meta)})
    meta["weights_sha256"] = _sha256(path / "model.safetensors")
    (path / "model.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_modes": 6}, r"the output layer has 10 outputs but the metadata says 12"),
        ({"architecture": "resnet", "arch_options": {}}, "are not those of architecture 'resnet'"),
        ({"input_shape": [3, 64, 64]}, r"tensor 'head.1.weight'.*input shape \(3, 64, 64\)"),
        ({"preset": "network3"}, "preset 'network3' is kind 'detection'"),
        ({"format_version": 99}, "newer than this napari-reflao"),
    ],
)
def test_loading_refuses_metadata_that_does_not_fit_the_tensors(tmp_path, changes, message):
    spec = _small_spec()
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    _rewrite_metadata(path, **changes)
    with pytest.raises(ModelFileError, match=message):
        load_model(path)


def test_saving_refuses_a_spec_that_does_not_describe_the_module(tmp_path):
    model = build_from_spec(_small_spec(n_modes=5))
    with pytest.raises(ModelFileError, match="output layer has 10 outputs"):
        save_model(model, _small_spec(n_modes=6), tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_a_tampered_or_truncated_weights_file_is_refused(tmp_path):
    spec = _small_spec()
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    weights = path / "model.safetensors"
    good = weights.read_bytes()
    tampered = bytearray(good)
    tampered[-100] ^= 0x01  # one bit of one weight
    weights.write_bytes(bytes(tampered))
    with pytest.raises(ModelFileError, match=r"does not match the SHA-256 recorded in model\.json"):
        load_model(path)
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(ModelFileError, match="truncated, modified"):
        load_model(path)
    # the weights file on its own has no hash to check: the safetensors parser catches it
    with pytest.raises(ModelFileError, match="not a readable safetensors file"):
        load_model(weights)
    weights.write_bytes(good)
    text = (path / "model.json").read_text()
    (path / "model.json").write_text(text[: len(text) // 2])
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_model(path)


def test_loading_never_unpickles(tmp_path):
    spec = _small_spec()
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (marker.write_text, ("unpickled",))

    # a pickle in place of the weights, with model.json updated to its hash
    (path / "model.safetensors").write_bytes(pickle.dumps(Exploit()))
    from napari_reflao._util import sha256_file as _sha256

    meta = json.loads((path / "model.json").read_text())
    meta["weights_sha256"] = _sha256(path / "model.safetensors")
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="not a readable safetensors file"):
        load_model(path)
    assert not marker.exists()


def test_a_shipped_model_name_resolves_inside_the_package(tmp_path, monkeypatch):
    from napari_reflao.network import _files

    monkeypatch.setattr(_files.resources, "files", lambda _: tmp_path / "pkg")  # none shipped
    with pytest.raises(ModelFileError, match="shipped model 'network2' is not installed"):
        load_model("network2")
    spec = _small_spec("network2")
    save_model(_trained_looking(spec), spec, tmp_path / "pkg" / "models" / "network2")
    assert resolve_model_path("network2") == tmp_path / "pkg" / "models" / "network2"
    assert load_model("network2")[1].preset == "network2"
    assert resolve_model_path("somewhere/else") == type(tmp_path)("somewhere/else")


# ----------------------------------------------------------------------------- inference
def test_predict_returns_radians_per_path_with_piston_zero():
    spec = _small_spec("network1")
    model = _trained_looking(spec)
    x = np.random.default_rng(1).integers(0, 256, (5, *SMALL), dtype=np.uint8)
    out = predict(model, spec, x, batch_size=2)
    assert set(out) == {"exc", "det", "exc_sigma", "det_sigma"}
    assert out["exc_sigma"] is None and out["det_sigma"] is None  # no variance head
    for name in ("exc", "det"):
        assert out[name].shape == (5, 5) and out[name].dtype == np.float32
        np.testing.assert_array_equal(out[name][:, 0], 0.0)
    raw = model(torch.as_tensor(x).float() / 255).detach().numpy()
    np.testing.assert_allclose(out["exc"][:, 1:], raw[:, 1:5], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["det"][:, 1:], raw[:, 6:], rtol=1e-5, atol=1e-6)
    single = predict(model, spec, x[0])
    np.testing.assert_allclose(single["det"], out["det"][:1], rtol=1e-5, atol=1e-6)


def test_a_detection_network_predicts_no_excitation():
    spec = _small_spec("network3")
    out = predict(_trained_looking(spec), spec, np.zeros((2, *SMALL), np.uint8))
    assert out["exc"] is None and out["det"].shape == (2, 5)


def test_predict_wants_8_bit_stacks_of_the_trained_shape():
    spec = _small_spec()
    model = _trained_looking(spec)
    with pytest.raises(ValueError, match="uint8"):
        predict(model, spec, np.zeros((1, *SMALL), np.float32))
    with pytest.raises(ValueError, match=r"shape \(B, 3, 32, 32\)"):
        predict(model, spec, np.zeros((1, 3, 64, 64), np.uint8))


def test_weights_are_plain_safetensors(tmp_path):
    spec = _small_spec()
    path = save_model(_trained_looking(spec), spec, tmp_path / "m")
    tensors = load_file(path / "model.safetensors")
    assert tensors["head.4.weight"].shape == (10, 16)
    meta = json.loads((path / "model.json").read_text())
    assert meta["format"] == "napari-reflao-model" and meta["n_modes"] == 5
    assert meta["input_normalisation"] == "divide_by_255"
