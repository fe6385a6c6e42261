"""Model and variance-head files: every piece of metadata checked, nothing allocated blindly,
every file written atomically with the permissions the umask gives (issue 30, classes C and E).
"""

from __future__ import annotations

import errno
import json
import os
import stat

import numpy as np
import pytest
import torch
from torch import nn

from napari_reflao.network import (
    ModelFileError,
    UncertaintyHead,
    _files,
    attach_uncertainty,
    build_from_spec,
    load_model,
    penultimate_features,
    predict,
    save_model,
    save_uncertainty,
    spec_for_preset,
)
from napari_reflao.network._files import (
    UNCERTAINTY_METADATA_FILE,
    UNCERTAINTY_WEIGHTS_FILE,
    WEIGHTS_FILE,
)

SMALL = (3, 32, 32)


def _spec():
    return spec_for_preset("network3", n_modes=5, input_shape=SMALL, architecture="paper",
                           arch_options={"padding": "same", "dense": 16})


def _model(spec, seed=0) -> nn.Module:
    torch.manual_seed(seed)
    return build_from_spec(spec).eval()


def _width(model) -> int:
    f, _ = penultimate_features(model, torch.zeros((1, *SMALL)))
    return int(f.shape[1])


def _sha(path) -> str:
    return json.loads((path / "model.json").read_text())["weights_sha256"]


def _with_head(tmp_path, n_features=None, edit=None):
    """A saved model with a head (``n_features`` wide; ``edit(head)`` changes it first)."""
    spec = _spec()
    model = _model(spec)
    path = save_model(model, spec, tmp_path / "m")
    torch.manual_seed(1)
    head = UncertaintyHead(n_features or _width(model), spec.n_outputs, hidden=8).eval()
    if edit is not None:
        with torch.no_grad():
            edit(head)
    save_uncertainty(head, {"model_weights_sha256": _sha(path), "outputs": ["det"],
                            "n_modes": 5}, path)
    return path, model, spec


def _stacks(n=3):
    return np.random.default_rng(2).integers(0, 256, (n, *SMALL), dtype=np.uint8)


# ------------------------------------------------------------------ C: metadata and shapes
def test_an_edited_uncertainty_json_is_refused_before_any_head_is_built(tmp_path, monkeypatch):
    path, _, _ = _with_head(tmp_path)
    meta_path = path / UNCERTAINTY_METADATA_FILE
    meta = json.loads(meta_path.read_text())
    meta["n_features"] = meta["hidden"] = 65536  # 17 GB of float32 if built
    meta_path.write_text(json.dumps(meta))
    built = []

    class Recording(UncertaintyHead):
        def __init__(self, n_features, n_outputs, **kw):
            built.append((n_features, kw.get("hidden")))
            if n_features * kw.get("hidden", 256) > 10**7:
                raise AssertionError(f"allocating a {n_features} x {kw.get('hidden')} head")
            super().__init__(n_features, n_outputs, **kw)

    monkeypatch.setattr(_files, "UncertaintyHead", Recording)
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    assert str(info.value).count("\n") == 0
    assert UNCERTAINTY_METADATA_FILE in str(info.value)
    assert all(n * h <= 10**7 for n, h in built)


def test_a_head_json_that_only_declares_other_sizes_is_refused(tmp_path):
    # the sizes agree with nothing in the (hashed) weights file: refused, naming the file
    path, _, _ = _with_head(tmp_path)
    meta_path = path / UNCERTAINTY_METADATA_FILE
    meta = json.loads(meta_path.read_text())
    meta["hidden"] = 9
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="uncertainty"):
        load_model(path)


def test_a_consistent_head_of_another_width_is_refused_at_load_in_one_line(tmp_path):
    # a forged head 5 features wider than the network's penultimate layer (3077 for 3072),
    # with every file and hash consistent: it would only fail deep inside predict
    probe = _model(_spec())
    width = _width(probe)
    path, _, _ = _with_head(tmp_path, n_features=width + 5)
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    text = str(info.value)
    assert "\n" not in text and UNCERTAINTY_WEIGHTS_FILE in text
    assert f"{width + 5}" in text and f"{width}" in text


def test_a_head_with_a_zero_feature_std_is_refused_at_load(tmp_path):
    path, _, _ = _with_head(tmp_path, edit=lambda h: h.feature_std.__setitem__(0, 0.0))
    with pytest.raises(ModelFileError, match="feature_std"):
        load_model(path)


def test_a_head_with_a_nonpositive_temperature_is_refused_at_load(tmp_path):
    path, _, _ = _with_head(tmp_path, edit=lambda h: h.sigma_scale.__setitem__(2, -1.0))
    with pytest.raises(ModelFileError, match="sigma_scale"):
        load_model(path)


def test_predict_refuses_a_head_that_gives_nan_sigmas(tmp_path):
    spec = _spec()
    model = _model(spec)
    head = UncertaintyHead(_width(model), spec.n_outputs, hidden=8).eval()
    with torch.no_grad():
        head.feature_std.zero_()  # 0 / 0 for a feature equal to its mean: NaN
        head.feature_mean.copy_(penultimate_features(model, torch.zeros((1, *SMALL)))[0][0])
    attach_uncertainty(model, head)
    with pytest.raises(ValueError, match="variance head") as info:
        predict(model, spec, np.zeros((2, *SMALL), np.uint8))
    assert "\n" not in str(info.value)


def test_a_good_head_still_loads_and_predicts(tmp_path):
    path, _, _ = _with_head(tmp_path)
    model, spec = load_model(path)
    out = predict(model, spec, _stacks())
    assert np.isfinite(out["det_sigma"]).all() and (out["det_sigma"][:, 1:] > 0).all()


# ------------------------------------------------------------------ E: writers
@pytest.fixture
def umask022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_model_and_head_files_get_the_umasks_permissions(tmp_path, umask022):
    path, _, _ = _with_head(tmp_path)
    assert _mode(path) == 0o755
    for name in ("model.json", WEIGHTS_FILE, UNCERTAINTY_METADATA_FILE,
                 UNCERTAINTY_WEIGHTS_FILE):
        assert _mode(path / name) == 0o644, name
    os.umask(0o002)  # a group-shared folder
    again = save_model(_model(_spec()), _spec(), tmp_path / "shared")
    assert _mode(again) == 0o775 and _mode(again / WEIGHTS_FILE) == 0o664


def test_a_failed_save_keeps_the_previous_model_and_head(tmp_path, monkeypatch):
    path, _, spec = _with_head(tmp_path)
    before = {p.name: p.read_bytes() for p in path.iterdir()}

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left on device"):
        save_model(_model(spec, seed=3), spec, path)
    with pytest.raises(OSError, match="No space left on device"):
        save_uncertainty(UncertaintyHead(_width(_model(spec)), spec.n_outputs, hidden=8),
                         {"model_weights_sha256": _sha(path), "outputs": ["det"],
                          "n_modes": 5}, path)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before  # nothing left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    load_model(path)


def test_a_model_json_nested_without_end_is_a_model_file_error(tmp_path):
    path = save_model(_model(_spec()), _spec(), tmp_path / "m")
    (path / "model.json").write_text("[" * 100_000)
    with pytest.raises(ModelFileError, match=r"model\.json"):
        load_model(path)


def test_an_uncertainty_json_nested_without_end_is_a_model_file_error(tmp_path):
    path, _, _ = _with_head(tmp_path)
    (path / UNCERTAINTY_METADATA_FILE).write_text('{"a": ' + "[" * 100_000)
    with pytest.raises(ModelFileError, match=UNCERTAINTY_METADATA_FILE):
        load_model(path)
