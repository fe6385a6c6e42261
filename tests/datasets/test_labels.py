"""``verify_store`` / ``reflao check`` check the labels (issue 30, class E).

A coefficient chunk copied in from another store decodes, is finite and has the right shape:
only re-deriving the labels from ``(seed, index)`` finds it. A repair then rewrites exactly that
chunk's labels (its images were rendered from the right ones).
"""

from __future__ import annotations

import shutil
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from napari_reflao.cli import main
from napari_reflao.datasets import generate_dataset, open_store, repair_store, verify_store
from napari_reflao.optics import OpticalParams

if TYPE_CHECKING:
    from pathlib import Path

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
KW: dict[str, Any] = {"kind": "independent", "scale": 0.1, "n_modes": 6, "params": TINY,
                      "chunk_size": 8}
N = 30  # chunks 0-3, the last one partial
CHUNK1 = "coefficients/c/1/0/0"


def _data_files(path: Path) -> dict[str, bytes]:
    return {
        str(f.relative_to(path)): f.read_bytes()
        for array in ("images", "coefficients")
        for f in sorted((path / array).rglob("*"))
        if f.is_file()
    }


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> tuple[Path, Path]:
    """Two stores of the same layout: seed 7 (ours) and seed 8 (the other)."""
    root = tmp_path_factory.mktemp("labels")
    ours, other = root / "ours.zarr", root / "other.zarr"
    generate_dataset(ours, n_samples=N, seed=7, **KW)
    generate_dataset(other, n_samples=N, seed=8, **KW)
    return ours, other


@pytest.fixture
def swapped(tmp_path, stores) -> Path:
    """Ours, with chunk 1 of its labels taken from the other store."""
    ours, other = stores
    path = tmp_path / "d.zarr"
    shutil.copytree(ours, path)
    shutil.copyfile(other / CHUNK1, path / CHUNK1)
    return path


def test_a_label_chunk_from_another_store_is_found(swapped):
    report = verify_store(swapped)
    assert not report.ok and report.bad_chunks() == [1] and report.bad_chunks("images") == []
    problem = report.problems[0]
    assert problem.key == CHUNK1 and problem.samples == (8, 16)
    assert problem.problem.startswith(
        "holds labels that are not what (seed, index) gives (8 of 8 samples, 8 first, by up to"
    )
    assert verify_store(swapped, labels=False).ok  # what the check saw before


def test_reflao_check_says_so_and_the_repair_rewrites_only_those_labels(
    swapped, stores, capsys
):
    ours, _ = stores
    assert main(["check", str(swapped)]) == 2
    out = capsys.readouterr().out
    assert f"{CHUNK1} (samples 8-15) holds labels that are not what (seed, index) gives" in out
    images_before = {k: v for k, v in _data_files(swapped).items() if k.startswith("images/")}
    assert main(["simulate", "--resume", "--repair", "--out", str(swapped)]) == 0
    assert "repaired: rewrote the labels of chunk 1 (8 samples)" in capsys.readouterr().out
    assert _data_files(swapped) == _data_files(ours)  # byte for byte
    assert {k: v for k, v in _data_files(swapped).items() if k.startswith("images/")} \
        == images_before  # no image was re-rendered
    assert main(["check", str(swapped)]) == 0
    assert "all present and decoding, labels as (seed, index) gives" in capsys.readouterr().out


def test_the_repair_report_names_the_relabelled_chunks(swapped):
    report = repair_store(swapped)
    assert report.repaired_chunks == [1] and report.relabelled_chunks == [1]
    assert report.to_dict()["relabelled_chunks"] == [1]


def test_one_edited_label_is_found(tmp_path, stores):
    ours, _ = stores
    path = tmp_path / "d.zarr"
    shutil.copytree(ours, path)
    store = open_store(path, writable=True)
    c = store.read_coefficients(16, 24)
    c[5, 1, 3] = np.nextafter(c[5, 1, 3], np.float32(np.inf))  # one float32 step
    store._rewrite_chunk(2, None, c)
    report = verify_store(path)
    assert report.bad_chunks() == [2]
    assert "(1 of 8 samples, 21 first, by up to" in report.problems[0].problem


def test_labels_of_every_chunk_at_odds_are_not_rewritten(tmp_path, stores):
    # every chunk differs: a store drawn by another version, whose images show its own labels
    ours, other = stores
    path = tmp_path / "d.zarr"
    shutil.copytree(ours, path)
    for f in (other / "coefficients" / "c").rglob("*"):
        if f.is_file():
            shutil.copyfile(f, path / f.relative_to(other))
    before = _data_files(path)
    assert verify_store(path).bad_chunks() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match=r"the labels of every chunk differ .* nothing was "
                                         r"changed"):
        repair_store(path)
    assert _data_files(path) == before


def test_a_range_draw_store_checks_its_labels_too(tmp_path):
    from napari_reflao.datasets import Draw

    kw = {**KW, "draw": Draw.parse("log-uniform:0.05:0.5", "recipe,smooth")}
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    generate_dataset(a, n_samples=16, seed=1, **kw)
    generate_dataset(b, n_samples=16, seed=2, **kw)
    assert verify_store(a).ok
    shutil.copyfile(b / "coefficients/c/0/0/0", a / "coefficients/c/0/0/0")
    assert verify_store(a).bad_chunks() == [0]
