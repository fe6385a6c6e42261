"""``reflao simulate`` and ``reflao check``: datasets from the command line, run in-process."""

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
    assert "-n/--n-samples: must be >= 1, got 0" in capsys.readouterr().err  # argparse names it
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


# ----------------------------------------------------------------------------- check and repair
def _tiny_store(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    """30 samples in chunks of 8 (as tests/datasets/test_bad_stores.py): 4 chunks."""
    out = tmp_path / "d.zarr"
    _simulate(capsys, "--kind", "independent", "-n", "30", "--chunk-size", "8", "--seed", "7",
              "--out", str(out), *TINY)
    return out


def test_a_lost_shard_is_found_by_check_and_repaired_by_simulate_repair(tmp_path, capsys):
    store = _tiny_store(tmp_path, capsys)
    assert main(["check", str(store)]) == 0
    assert "30 samples in 4 chunks, all present and decoding" in capsys.readouterr().out
    before = (store / "images/c/1/0/0/0").read_bytes()
    (store / "images/c/1/0/0/0").unlink()

    assert main(["check", str(store)]) == 2  # damaged: exit 2, the damage on stdout
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert "images/c/1/0/0/0 (samples 8-15) is missing" in out
    assert f"run `reflao simulate --resume --repair --out {store}`" in out
    assert main(["check", str(store), "--json"]) == 2
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] is False and d["bad_chunks"] == [1] and d["damaged_samples"] == 8
    assert d["problems"][0]["key"] == "images/c/1/0/0/0" and d["command"]["name"] == "check"

    # no --kind, no -n: the store's own parameters
    assert main(["simulate", "--resume", "--repair", "--out", str(store)]) == 0
    out = capsys.readouterr().out
    assert "repaired: re-rendered chunk 1 (8 samples)" in out and "30/30 samples" in out
    assert (store / "images/c/1/0/0/0").read_bytes() == before  # the same bytes again
    assert main(["check", str(store)]) == 0
    assert "all present and decoding" in capsys.readouterr().out


def test_check_lists_every_damaged_file_and_repair_reports_them(tmp_path, capsys):
    store = _tiny_store(tmp_path, capsys)
    (store / "images/c/1/0/0/0").unlink()
    (store / "coefficients/c/3/0/0").unlink()
    assert main(["check", str(store)]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{store}: damaged, 2 files (14 of 30 samples")
    assert lines[1:] == ["  images/c/1/0/0/0 (samples 8-15) is missing",
                         "  coefficients/c/3/0/0 (samples 24-29) is missing"]
    # --repair implies --resume; with --kind and -n it repairs, then continues the store
    d = _simulate(capsys, "--repair", "--kind", "independent", "-n", "30", "--seed", "7",
                  "--out", str(store), *TINY)
    assert d["repaired_chunks"] == [1, 3] and d["n_repaired"] == 14 and d["n_completed"] == 30
    assert main(["check", str(store), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_repair_refuses_overwrite_and_half_a_description(tmp_path, capsys):
    store = str(tmp_path / "d.zarr")
    assert main(["simulate", "--repair", "--overwrite", "--out", store]) == 2
    assert "give one of them" in capsys.readouterr().err
    assert main(["simulate", "--repair", "--kind", "coupled", "--out", store]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "required: -n/--n-samples" in err
    assert main(["simulate", "--out", store]) == 2  # without --repair both stay required
    assert "required: --kind, -n/--n-samples" in capsys.readouterr().err
    assert main(["simulate", "--repair", "--out", store, "--pupil-size", "32"]) == 2
    assert "reads the optics and the layout from the store" in capsys.readouterr().err
    assert main(["simulate", "--repair", "--out", store]) == 2
    assert f"dataset store {store} does not exist" in capsys.readouterr().err
    assert main(["check", store]) == 2
    assert f"dataset store {store} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "d.zarr").exists()


def test_check_and_simulate_show_progress_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    from napari_reflao.cli import _common

    store = _tiny_store(tmp_path, capsys)
    monkeypatch.setattr(_common, "_on_terminal", lambda: True)
    assert main(["check", str(store)]) == 0
    captured = capsys.readouterr()
    assert "check: " in captured.err and "/4 [" in captured.err  # chunks, on stderr
    assert "check" not in captured.out.replace(str(store), "")
    assert main(["check", str(store), "--json"]) == 0  # --json: no bar
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(_common, "_on_terminal", lambda: False)  # piped
    assert main(["check", str(store)]) == 0
    assert capsys.readouterr().err == ""


def test_simulate_through_the_devices_takes_a_shipped_config_by_name(tmp_path, monkeypatch,
                                                                     capsys):
    """`--config reflao_sim.cfg` from a folder that holds no such file: the shipped one."""
    from napari_reflao.acquisition import Microscope
    from napari_reflao.cli import main
    from napari_reflao.devices import find_config

    monkeypatch.chdir(tmp_path)

    def argv(config: str) -> list[str]:
        return ["simulate", "--kind", "detection", "-n", "2", "--out", str(tmp_path / "s"),
                "--backend", "devices", "--config", config, "--modes", "6", "--json"]

    assert main(argv("reflao_sim.cfg")) == 0
    assert json.loads(capsys.readouterr().out)["n_completed"] == 2
    store = open_store(tmp_path / "s")
    assert store.attrs["config"] == str(find_config("reflao_sim.cfg"))  # where it was found
    mic = Microscope.from_config("reflao_sim.cfg")
    try:
        assert mic.config_path == str(find_config("reflao_sim.cfg"))  # where it lies
    finally:
        mic.close()
    assert main(argv("nowhere.cfg")) == 2
    assert "`reflao config` lists the shipped ones" in capsys.readouterr().err
