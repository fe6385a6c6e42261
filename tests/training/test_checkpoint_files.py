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
