"""``reflao simulate``: datasets from the command line, run in-process."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao.cli import main
from napari_reflao.datasets import draw_modulations, open_store

if TYPE_CHECKING:
    import pytest

TINY = ["--modes", "6", "--pupil-size", "32", "--camera-size", "32", "--scale", "0.1"]


def _simulate(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(["simulate", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on one line
    return json.loads(out)


def test_simulate_json_reports_the_store_and_the_speed(tmp_path, capsys):
    out = tmp_path / "d.zarr"
    d = _simulate(capsys, "--kind", "coupled", "-n", "10", "--seed", "3", "--chunk-size", "4",
                  "--out", str(out), *TINY)
    assert d["path"] == str(out) and d["kind"] == "coupled" and d["n_samples"] == 10
    assert d["n_completed"] == 10 and d["n_generated"] == 10 and d["backend"] == "direct"
    assert d["elapsed_s"] > 0 and d["samples_per_s"] > 0
    assert d["command"]["name"] == "simulate"
    store = open_store(out)
    images, coefficients = store.read()
    assert images.shape == (10, 3, 32, 32) and images.dtype == np.uint8
    expected = draw_modulations("coupled", 3, 0, 10, 6, 0.1).astype(np.float32)
    np.testing.assert_array_equal(coefficients, expected)
    a = store.attrs
    assert a["chunk_size"] == 4 and a["camera"]["noise"] is True
    assert a["optics"]["imperfections"]["exc_slm_offset_mm"] > 0  # typical by default


def test_simulate_never_overwrites_without_overwrite_and_resumes(tmp_path, capsys):
    out = str(tmp_path / "d.zarr")
    args = ["--kind", "independent", "--out", out, "--chunk-size", "4", *TINY]
    _simulate(capsys, *args, "-n", "6")
    assert main(["simulate", *args, "-n", "6"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err and "--overwrite" in err
    d = _simulate(capsys, *args, "-n", "10", "--resume")  # grow it
    assert d["resumed"] and d["start"] == 4 and d["n_completed"] == 10
    assert main(["simulate", *args, "-n", "10", "--resume", "--seed", "5"]) == 2
    assert "its seed is 0 but 5 was asked" in capsys.readouterr().err
    d = _simulate(capsys, *args, "-n", "4", "--overwrite", "--noiseless", "--ideal")
    assert open_store(out).attrs["camera"]["noise"] is False
    assert main(["simulate", *args, "-n", "4", "--overwrite", "--resume"]) == 2  # argparse


def test_simulate_rejects_bad_input_in_one_line(tmp_path, capsys):
    out = str(tmp_path / "d.zarr")
    assert main(["simulate", "--kind", "independent", "-n", "0", "--out", out, *TINY]) == 2
    assert "n_samples must be an integer >= 1" in capsys.readouterr().err
    assert main(["simulate", "--kind", "independent", "-n", "4", "--out", out, *TINY,
                 "--config", "x.cfg"]) == 2
    assert "--config is only used with --backend devices" in capsys.readouterr().err
    assert not (tmp_path / "d.zarr").exists()


def test_simulate_devices_backend_needs_a_config(tmp_path, capsys):
    out = str(tmp_path / "d.zarr")
    base = ["simulate", "--kind", "independent", "-n", "4", "--out", out, "--backend", "devices"]
    assert main(base) == 2
    assert "needs --config" in capsys.readouterr().err
    assert main([*base, "--pupil-size", "32", "--config", "x.cfg"]) == 2
    assert "direct backend only" in capsys.readouterr().err
    assert main([*base, "--config", "x.cfg"]) == 2
    assert "config file x.cfg does not exist" in capsys.readouterr().err
    assert not (tmp_path / "d.zarr").exists()


def test_simulate_devices_backend_records_the_simulated_rig(tmp_path, capsys):
    cfg = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
    out = tmp_path / "d.zarr"
    args = ["--kind", "detection", "--out", str(out), "--chunk-size", "2", "--modes", "6",
            "--backend", "devices", "--config", str(cfg)]
    d = _simulate(capsys, *args, "-n", "2")
    assert d["backend"] == "devices" and d["n_completed"] == 2
    d = _simulate(capsys, *args, "-n", "4", "--resume")
    assert d["start"] == 2 and d["n_completed"] == 4
    store = open_store(out)
    images, coefficients = store.read()
    assert images.dtype == np.uint8 and images.shape[:2] == (4, 3) and images.max() > 0
    np.testing.assert_array_equal(
        coefficients, draw_modulations("detection", 0, 0, 4, 6, 0.25).astype(np.float32)
    )
    a = store.attrs
    assert a["config"] == str(cfg.resolve()) and len(a["config_sha256"]) == 64
    assert a["acquisition"]["stack_shape"] == list(images.shape[1:])
