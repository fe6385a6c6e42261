"""Checkpoints: written atomically with the umask's permissions, read back safely (issue 30)."""

from __future__ import annotations

import errno
import json
import os
import stat

import pytest
import torch

from napari_reflao.training._checkpoint import (
    _CKPT_KEY,
    CheckpointError,
    _save_checkpoint,
    load_checkpoint,
)


def _parts():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    return model, opt


def test_a_checkpoint_gets_the_umasks_permissions(tmp_path):
    model, opt = _parts()
    old = os.umask(0o027)
    try:
        _save_checkpoint(tmp_path / "c.safetensors", model, opt, {"state": {"epoch": 1}})
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "c.safetensors").st_mode) == 0o640
    meta, state, _ = load_checkpoint(tmp_path / "c.safetensors")
    assert meta["state"] == {"epoch": 1} and set(state) == {"weight", "bias"}


def test_a_checkpoint_that_cannot_be_written_keeps_the_previous_one(tmp_path, monkeypatch):
    model, opt = _parts()
    path = tmp_path / "c.safetensors"
    _save_checkpoint(path, model, opt, {"state": {"epoch": 1}})
    before = path.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=f"{path}.*No space left on device"):
        _save_checkpoint(path, model, opt, {"state": {"epoch": 2}})
    monkeypatch.undo()
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["c.safetensors"]


def test_a_checkpoint_header_nested_without_end_is_a_checkpoint_error(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "c.safetensors"
    save_file({"model.w": torch.zeros(2)}, str(path), metadata={_CKPT_KEY: "[" * 100_000})
    with pytest.raises(CheckpointError, match="metadata"):
        load_checkpoint(path)
    save_file({"model.w": torch.zeros(2)}, str(path), metadata={_CKPT_KEY: json.dumps([1])})
    with pytest.raises(CheckpointError, match="metadata"):
        load_checkpoint(path)


def test_a_checkpoint_whose_metadata_was_edited_is_refused(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    model, opt = _parts()
    path = tmp_path / "c.safetensors"
    _save_checkpoint(path, model, opt, {"state": {"epoch": 1, "global_step": 10}})
    with safe_open(str(path), framework="pt") as f:
        header = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta = json.loads(header[_CKPT_KEY])
    meta["state"]["global_step"] = 10**9  # the tensors untouched, their digest still right
    save_file(tensors, str(path), metadata={_CKPT_KEY: json.dumps(meta)})
    with pytest.raises(CheckpointError, match="metadata"):
        load_checkpoint(path)


def test_resume_from_a_checkpoint_of_other_tensors_is_one_line_exit_2(tmp_path, capsys):
    from napari_reflao.cli import main

    tiny = ["train", "--preset", "network3", "--on-the-fly", "--camera-size", "32",
            "--pupil-size", "32", "--modes", "5", "--scale", "0.1", "--padding", "same",
            "--batch-size", "8", "--device", "cpu", "--steps-per-epoch", "1", "--val-size", "8",
            "--out", str(tmp_path / "r"), "--json"]
    assert main([*tiny, "--epochs", "1"]) == 0
    capsys.readouterr()
    meta, _, _ = load_checkpoint(tmp_path / "r")
    meta = {k: v for k, v in meta.items() if k not in ("ema_state", "format", "format_version",
                                                       "tensors_sha256", "meta_sha256")}
    model, opt = _parts()  # another network's tensors, with this run's metadata
    _save_checkpoint(tmp_path / "r" / "checkpoint.safetensors", model, opt, meta)
    assert main([*tiny, "--epochs", "2", "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoint" in err and "internal error" not in err, err
