"""The shared file helpers: atomic writes with the umask's mode, bounded JSON reads."""

from __future__ import annotations

import errno
import json
import os
import stat

import pytest

from napari_reflao._util import atomic_write_text, read_json


def test_atomic_write_replaces_and_keeps_umask_mode(tmp_path):
    target = tmp_path / "m.json"
    target.write_text("old")
    old = os.umask(0o022)
    try:
        atomic_write_text(target, "new")
    finally:
        os.umask(old)
    assert target.read_text() == "new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]  # no temporary left behind


def test_atomic_write_failure_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "m.json"
    target.write_text("previous valid")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=r"could not write .*m\.json: No space left.*kept"):
        atomic_write_text(target, "x" * 1000)
    assert target.read_text() == "previous valid"
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_read_json_reads_plain_data_with_brackets_in_strings(tmp_path):
    f = tmp_path / "a.json"
    data = {"s": "[[[[{{{{\\\"]]", "v": [1, [2, [3]]]}
    f.write_text(json.dumps(data))
    assert read_json(f, max_depth=4) == data  # {, [, [, [


@pytest.mark.parametrize("content, match", [
    ("[" * 100000 + "]" * 100000, "nested deeper than 32"),
    ("{\"a\": 1", "not valid JSON"),
    (b"\xff\xfe", "not valid JSON"),
])
def test_read_json_refuses_bad_content_with_value_error(tmp_path, content, match):
    f = tmp_path / "bad.json"
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content)
    with pytest.raises(ValueError, match=match):
        read_json(f, what="settings file")


def test_read_json_refuses_a_huge_file_before_reading_it_all(tmp_path):
    f = tmp_path / "big.json"
    f.write_text("[" + "0," * 1000 + "0]")
    with pytest.raises(ValueError, match="larger than 100 bytes"):
        read_json(f, max_bytes=100)


def test_read_json_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_json(tmp_path / "none.json")


def test_read_json_depth_ignores_escaped_quotes_and_brackets_in_strings(tmp_path):
    f = tmp_path / "a.json"
    data = ["a\"[[[[[[", "\\", "[[[[[[[[\\\"{{{{{"]
    f.write_text(json.dumps(data))
    assert read_json(f, max_depth=1) == data
