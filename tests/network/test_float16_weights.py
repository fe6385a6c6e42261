"""Weights stored in float16, loaded as float32: half the file, the same network to rounding."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from napari_reflao.network import (
    SHIPPED_MODELS,
    ModelFileError,
    UncertaintyHead,
    build_from_spec,
    load_model,
    load_uncertainty,
    penultimate_features,
    predict,
    resolve_model_path,
    save_model,
    save_uncertainty,
    spec_for_preset,
    uncertainty_head,
)
from napari_reflao.network._files import (
    METADATA_FILE,
    UNCERTAINTY_METADATA_FILE,
    UNCERTAINTY_WEIGHTS_FILE,
    WEIGHTS_FILE,
)

SMALL = (3, 32, 32)
REPO = Path(__file__).parents[2]


def _spec(preset="network3"):
    return spec_for_preset(preset, n_modes=5, input_shape=SMALL,
                           arch_options={"padding": "same", "dense": 16})


def _model(spec, seed=0) -> nn.Module:
    torch.manual_seed(seed)
    model = build_from_spec(spec)
    with torch.no_grad():  # batch-norm statistics that a round trip must carry
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def _head(model, spec) -> UncertaintyHead:
    torch.manual_seed(1)
    f, _ = penultimate_features(model, torch.zeros((1, *SMALL)))
    head = UncertaintyHead(f.shape[1], spec.n_outputs, hidden=8).eval()
    with torch.no_grad():
        head.sigma_scale.copy_(torch.linspace(0.5, 1.1, spec.n_outputs))
    return head


def _stacks(n=6, seed=2):
    return np.random.default_rng(seed).integers(0, 256, (n, *SMALL), dtype=np.uint8)


def _dtypes(path: Path) -> dict[str, tuple[str, int]]:
    with safe_open(str(path), framework="pt") as f:
        return {k: (f.get_slice(k).get_dtype(), len(f.get_slice(k).get_shape())) for k in f.keys()}


def _sha(path: Path) -> str:
    return json.loads((path / METADATA_FILE).read_text())["weights_sha256"]


def test_float16_storage_halves_the_file_and_loads_as_float32_to_rounding(tmp_path):
    spec = _spec()
    model = _model(spec)
    full = save_model(model, spec, tmp_path / "f32")
    half = save_model(model, spec, tmp_path / "f16", weights_dtype="float16")
    size_full = (full / WEIGHTS_FILE).stat().st_size
    size_half = (half / WEIGHTS_FILE).stat().st_size
    assert size_half < 0.55 * size_full
    stored = _dtypes(half / WEIGHTS_FILE)
    # kernels and matrices in float16; biases, batch-norm statistics and the counter as they were
    assert {d for d, ndim in stored.values() if ndim >= 2} == {"F16"}
    assert {d for d, ndim in stored.values() if ndim < 2} == {"F32", "I64"}
    loaded, spec2 = load_model(half)
    assert spec2 == spec
    state = loaded.state_dict()
    for k, v in model.state_dict().items():
        assert state[k].dtype == v.dtype  # float32 in memory, whatever the file holds
        if v.is_floating_point():
            if v.dim() >= 2:
                torch.testing.assert_close(state[k], v, rtol=1e-3, atol=1e-4)
            else:
                assert torch.equal(state[k], v)
    want, got = predict(model, spec, _stacks()), predict(loaded, spec2, _stacks())
    change = np.abs(got["det"] - want["det"])
    assert change.max() < 1e-2 and change.max() > 0  # rounded, not lost, not ignored


def test_a_head_stored_in_float16_keeps_its_temperatures_exact(tmp_path):
    spec = _spec("network1")
    model = _model(spec)
    path = save_model(model, spec, tmp_path / "m", weights_dtype="float16")
    head = _head(model, spec)
    save_uncertainty(head, {"model_weights_sha256": _sha(path), "outputs": ["exc", "det"],
                            "n_modes": 5}, path, weights_dtype="float16")
    stored = _dtypes(path / UNCERTAINTY_WEIGHTS_FILE)
    assert stored["sigma_scale"] == ("F32", 1) and stored["net.0.weight"][0] == "F16"
    loaded, _ = load_model(path)
    got = uncertainty_head(loaded)
    assert got is not None and got.sigma_scale.dtype == torch.float32
    assert torch.equal(got.sigma_scale, head.sigma_scale)
    sig = predict(loaded, spec, _stacks())["exc_sigma"]
    assert sig is not None and np.all(sig[:, 1:] > 0)


def test_weights_beyond_float16s_range_are_refused_before_anything_is_written(tmp_path):
    spec = _spec()
    model = _model(spec)
    with torch.no_grad():
        next(p for p in model.parameters() if p.dim() >= 2).view(-1)[0] = 1e5
    with pytest.raises(ValueError, match=r"beyond float16's range.*weights_dtype='float32'"):
        save_model(model, spec, tmp_path / "m", weights_dtype="float16")
    assert not (tmp_path / "m").exists()
    save_model(model, spec, tmp_path / "m")  # float32 holds it


def test_an_unknown_storage_dtype_is_refused_with_the_choices(tmp_path):
    spec = _spec()
    with pytest.raises(ValueError, match="weights_dtype must be one of 'float32', 'float16'"):
        save_model(_model(spec), spec, tmp_path / "m", weights_dtype="bfloat16")


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float64])
def test_a_file_in_another_dtype_is_refused_naming_the_tensor(tmp_path, dtype):
    spec = _spec()
    path = save_model(_model(spec), spec, tmp_path / "m")
    weights = path / WEIGHTS_FILE
    with safe_open(str(weights), framework="pt") as f:
        header = f.metadata()
    tensors = load_file(str(weights))
    name = next(k for k, v in tensors.items() if v.dim() >= 2)
    tensors[name] = tensors[name].to(dtype)
    single = tmp_path / "single.safetensors"  # the header-only form: no hash to trip first
    save_file(tensors, str(single), metadata=header)
    with pytest.raises(ModelFileError, match=rf"{name}.*has dtype .*expected float32 or float16"):
        load_model(single)


def test_an_integer_counter_must_keep_its_dtype(tmp_path):
    spec = _spec()
    path = save_model(_model(spec), spec, tmp_path / "m")
    weights = path / WEIGHTS_FILE
    with safe_open(str(weights), framework="pt") as f:
        header = f.metadata()
    tensors = load_file(str(weights))
    name = next(k for k in tensors if k.endswith("num_batches_tracked"))
    tensors[name] = tensors[name].to(torch.float16)
    single = tmp_path / "single.safetensors"
    save_file(tensors, str(single), metadata=header)
    with pytest.raises(ModelFileError, match=rf"{name}.*expected torch.int64"):
        load_model(single)


def test_the_ship_script_converts_in_place_and_regenerates_the_heads_hash(tmp_path):
    spec = _spec("network1")
    model = _model(spec)
    path = save_model(model, spec, tmp_path / "m")
    f32_sha = _sha(path)
    head = _head(model, spec)
    save_uncertainty(head, {"model_weights_sha256": f32_sha, "outputs": ["exc", "det"],
                            "n_modes": 5, "calibration": {"coverage_1sigma": 0.68}}, path)
    head_f32_sha = json.loads((path / UNCERTAINTY_METADATA_FILE).read_text())["weights_sha256"]
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), str(path),
                        "--check", "4"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["bytes_after"] < 0.6 * report["bytes_before"]
    assert 0 < report["prediction_change_max_rad"] < 1e-2
    assert report["sigma_change_max_rad"] < 1e-2
    new_sha = _sha(path)
    assert new_sha != f32_sha and report["weights_sha256"] == new_sha
    loaded, spec2 = load_model(path)  # no stale-head warning: filterwarnings = error
    assert uncertainty_head(loaded) is not None
    storage = spec2.training["weights_storage"]
    assert storage["dtype"] == "float16" and storage["float32_weights_sha256"] == f32_sha
    _, meta = load_uncertainty(path, spec2, model_weights_sha256=new_sha)
    assert meta["calibration"]["coverage_1sigma"] == 0.68  # the records are carried over
    assert meta["weights_storage"]["float32_weights_sha256"] == head_f32_sha
    assert meta["weights_storage"]["model_float32_weights_sha256"] == f32_sha
    # converting again keeps the first float32 file as the origin
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "ship_model.py"), str(path),
                        "--check", "0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert load_model(path)[1].training["weights_storage"]["float32_weights_sha256"] == f32_sha


@pytest.mark.parametrize("name", SHIPPED_MODELS)
def test_every_shipped_model_is_stored_in_float16_with_its_lineage(name):
    path = resolve_model_path(name)
    stored = _dtypes(path / WEIGHTS_FILE)
    assert {d for d, ndim in stored.values() if ndim >= 2} == {"F16"}
    meta = json.loads((path / METADATA_FILE).read_text())
    storage = meta["training"]["weights_storage"]
    assert storage["dtype"] == "float16"
    assert len(storage["float32_weights_sha256"]) == 64
    assert storage["float32_weights_sha256"] != meta["weights_sha256"]
    if (path / UNCERTAINTY_METADATA_FILE).is_file():  # its head belongs to this file
        head = json.loads((path / UNCERTAINTY_METADATA_FILE).read_text())
        assert head["model_weights_sha256"] == meta["weights_sha256"]
        assert head["weights_storage"]["model_float32_weights_sha256"] == (
            storage["float32_weights_sha256"])
