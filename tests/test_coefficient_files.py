"""Issue 30 (classes C, D): coefficient files read and written safely, one sign convention."""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from napari_reflao.slm import load_coefficients, read_coefficients, save_coefficients


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize("text", [
    '{"exc_rad": ' + _nested(100_000) + "}",  # RecursionError today
    '{"exc_rad": [0, ' + "1" * 400 + "]}",  # an integer too large for a float: OverflowError
    "{}",  # read as flat today
    '{"kind": "napari-reflao correspondence matrix", "J": 2, "matrix": [[1, 0], [0, 1]]}',
    '{"exc_rad": [0, true]}',
    '{"exc_rad": [0, "1.5"]}',
    '{"exc_rad": [[0, 1], [2, 3]]}',
    '{"exc_rad": []}',
    '{"exc_rad": [0, 1], "content": "mystery"}',
    '[0, 1, 2]',
    '\xff\xfe',
], ids=["deep", "huge-int", "empty-object", "matrix", "bool", "string", "2-D", "empty-list",
        "content", "list", "not-utf8"])
def test_bad_json_content_is_a_value_error(tmp_path, text):
    p = tmp_path / "c.json"
    p.write_bytes(text.encode("latin-1") if text.startswith("\xff") else text.encode())
    with pytest.raises(ValueError, match=r"c\.json"):
        load_coefficients(p)


def test_a_correspondence_matrix_is_not_read_as_coefficients(tmp_path):
    from napari_reflao.correction import save_matrix

    p = save_matrix(np.diag([1.0, -1.0, -1.0, 1.0]), tmp_path / "m.json")
    with pytest.raises(ValueError, match="correspondence matrix"):
        load_coefficients(p)


def _npy_header(shape, dtype="<f8") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_a_npy_header_claiming_a_huge_array_is_refused_before_allocating(tmp_path):
    p = tmp_path / "huge.npy"
    p.write_bytes(_npy_header((2, 8 << 30)) + b"\0" * 64)  # 128 GiB claimed, 200 bytes given
    with pytest.raises(ValueError, match=r"huge\.npy"):
        load_coefficients(p)


@pytest.mark.parametrize("content", [b"", b"\x93NUMPY", b"garbage, not numpy"])
def test_a_zero_byte_or_truncated_npy_is_a_value_error(tmp_path, content):
    p = tmp_path / "c.npy"
    p.write_bytes(content)
    with pytest.raises(ValueError, match=r"c\.npy"):
        load_coefficients(p)


def test_a_npy_whose_data_is_shorter_than_its_header_is_a_value_error(tmp_path):
    p = tmp_path / "short.npy"
    p.write_bytes(_npy_header((2, 28)) + b"\0" * 100)
    with pytest.raises(ValueError, match=r"short\.npy"):
        load_coefficients(p)


@pytest.mark.parametrize("dtype", ["|O", "<c16", "|b1", "<U4"])
def test_a_npy_of_objects_complex_bools_or_text_is_refused(tmp_path, dtype):
    p = tmp_path / "odd.npy"
    p.write_bytes(_npy_header((2, 2), dtype) + b"\0" * 64)
    with pytest.raises(ValueError, match=r"odd\.npy"):
        load_coefficients(p)


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_a_missing_file_is_a_file_not_found_error_whatever_the_suffix(tmp_path, suffix):
    with pytest.raises(FileNotFoundError):
        load_coefficients(tmp_path / f"missing{suffix}")


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_save_refuses_what_load_refuses(tmp_path, suffix):
    p = tmp_path / f"c{suffix}"
    with pytest.raises(ValueError, match="finite"):
        save_coefficients(p, [0.0, np.nan], [0.0])
    with pytest.raises(ValueError, match="1-D"):
        save_coefficients(p, np.zeros((2, 3)), [0.0])
    with pytest.raises(ValueError, match="1-D"):
        save_coefficients(p, [], [0.0])
    assert not p.exists()


def test_a_prediction_cannot_be_saved_as_npy(tmp_path):
    # .npy has no room for what it holds: it is an SLM pattern, always
    with pytest.raises(ValueError, match=r"\.json"):
        save_coefficients(tmp_path / "p.npy", [0.0, 1.0], [0.0, 1.0], content="prediction")


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_the_same_pattern_saved_both_ways_reads_the_same(tmp_path, suffix):
    exc, det = np.zeros(28), np.zeros(28)
    exc[3], exc[4], det[5] = 0.5, -0.3, 0.2
    f = read_coefficients(save_coefficients(tmp_path / f"slm{suffix}", exc, det))
    assert f.content == "pattern"
    np.testing.assert_array_equal(f.exc_rad, exc)
    np.testing.assert_array_equal(f.det_rad, det)


def test_a_prediction_file_says_so(tmp_path):
    p = save_coefficients(tmp_path / "p.json", [0.0, 1.0], [0.0, -1.0], content="prediction",
                          exc_sigma_rad=[0.0, 0.1])
    f = read_coefficients(p)
    assert f.content == "prediction" and f.extra["exc_sigma_rad"] == [0.0, 0.1]
    # an older Correction widget's pattern file said "correction"
    p.write_text(json.dumps({"exc_rad": [0, 1], "content": "correction"}))
    assert read_coefficients(p).content == "pattern"


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_save_is_atomic_on_a_full_disk(tmp_path, monkeypatch, suffix):
    p = save_coefficients(tmp_path / f"c{suffix}", [0.0, 1.0], [0.0, 2.0])
    before = p.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="c" + suffix.replace(".", r"\.")):
        save_coefficients(p, [0.0, 3.0], [0.0, 4.0])
    assert p.read_bytes() == before
    assert [q.name for q in tmp_path.iterdir()] == [p.name]  # no temporary file left


def test_save_gives_the_umask_s_mode(tmp_path):
    old = os.umask(0o022)
    try:
        p = save_coefficients(tmp_path / "c.json", [0.0, 1.0], [0.0])
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644
