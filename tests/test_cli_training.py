"""``reflao train`` and ``reflao evaluate``, run in-process on tiny problems."""

from __future__ import annotations

import json

import pytest

from napari_reflao.cli import main

TINY = ["--camera-size", "32", "--pupil-size", "32", "--modes", "5", "--scale", "0.1",
        "--padding", "same", "--batch-size", "8", "--device", "cpu"]


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on one line
    return json.loads(out)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("run") / "net1"
    argv = ["train", "--preset", "network1", "--on-the-fly", *TINY, "--epochs", "1",
            "--steps-per-epoch", "2", "--val-size", "8", "--out", str(out), "--json"]
    assert main(argv) == 0
    return str(out)


def test_train_on_the_fly_prints_one_json_summary(capsys, tmp_path):
    d = _json(capsys, ["train", "--preset", "network3", "--on-the-fly", *TINY, "--epochs", "2",
                       "--steps-per-epoch", "1", "--val-size", "8", "--out", str(tmp_path / "r"),
                       "--json"])
    assert d["preset"] == "network3" and d["kind"] == "detection"
    assert d["epochs_completed"] == 2 and d["global_step"] == 2 and len(d["history"]) == 2
    assert d["best_val_mae_rad"] > 0
    assert (tmp_path / "r" / "model" / "model.json").is_file()
    # --resume with more epochs continues the same run
    d = _json(capsys, ["train", "--preset", "network3", "--on-the-fly", *TINY, "--epochs", "3",
                       "--steps-per-epoch", "1", "--val-size", "8", "--out", str(tmp_path / "r"),
                       "--resume", "--json"])
    assert d["epochs_completed"] == 3 and d["global_step"] == 3


def test_train_precision_bfloat16_is_recorded_and_a_wrong_one_refused(capsys, tmp_path,
                                                                      monkeypatch):
    from napari_reflao.training import _precision

    monkeypatch.setattr(_precision, "_bf16_is_native", lambda device: True)  # any CPU
    d = _json(capsys, ["train", "--preset", "network3", "--on-the-fly", *TINY, "--epochs", "1",
                       "--steps-per-epoch", "1", "--val-size", "8", "--precision", "bfloat16",
                       "--out", str(tmp_path / "r"), "--json"])
    assert d["epochs_completed"] == 1
    meta = json.loads((tmp_path / "r" / "model" / "model.json").read_text())
    assert meta["training"]["config"]["precision"] == "bfloat16"
    assert main(["train", "--preset", "network3", "--on-the-fly", "--precision", "float16"]) == 2
    assert "invalid choice: 'float16'" in capsys.readouterr().err


def test_train_without_json_reports_each_epoch(capsys, tmp_path):
    assert main(["train", "--preset", "network2", "--on-the-fly", *TINY, "--epochs", "1",
                 "--steps-per-epoch", "1", "--val-size", "4", "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "epoch 1/1: train" in out and "val MAE" in out and "best validation MAE" in out


def test_train_init_fine_tunes_a_model_and_refuses_a_missing_one(capsys, trained, tmp_path):
    d = _json(capsys, ["train", "--preset", "network1", "--on-the-fly", *TINY, "--epochs", "1",
                       "--steps-per-epoch", "1", "--val-size", "8", "--init", f"{trained}/model",
                       "--out", str(tmp_path / "ft"), "--json"])
    assert d["epochs_completed"] == 1
    meta = json.loads((tmp_path / "ft" / "model" / "model.json").read_text())
    assert meta["training"]["config"]["init_from"] == f"{trained}/model"
    assert main(["train", "--preset", "network1", "--on-the-fly", *TINY, "--epochs", "1",
                 "--init", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no model at" in err


def test_evaluate_prints_the_headline_errors_as_json(capsys, trained, tmp_path):
    fig = tmp_path / "h.png"
    d = _json(capsys, ["evaluate", "--model", f"{trained}/model", "--simulate", "12",
                       "--figure", str(fig), "--json"])
    assert d["n_samples"] == 12 and d["n_modes"] == 5
    for key in ("mae_exc", "mae_det", "random_pairing_mae_exc", "random_pairing_mae_det",
                "mae_even_exc", "mae_odd_exc", "mae_even_det", "mae_odd_det"):
        assert isinstance(d[key], float), key
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_evaluate_reads_a_dataset_store(capsys, trained, tmp_path):
    from napari_reflao.datasets import generate_dataset
    from napari_reflao.optics import OpticalParams

    store = tmp_path / "d.zarr"
    generate_dataset(store, kind="independent", n_samples=10, scale=0.1, seed=5, n_modes=5,
                     params=OpticalParams(pupil_size_px=32, camera_size_px=32), chunk_size=4)
    d = _json(capsys, ["evaluate", "--model", f"{trained}/model", "--data", str(store),
                       "--limit", "6", "--json"])
    assert d["n_samples"] == 6 and d["data_kind"] == "independent"
    assert main(["evaluate", "--model", f"{trained}/model", "--data", str(store)]) == 0
    assert "random" in capsys.readouterr().out


def test_bad_input_is_one_line_and_exit_code_2(capsys, tmp_path, monkeypatch):
    from napari_reflao.network import _files

    monkeypatch.setattr(_files.resources, "files", lambda _: tmp_path)  # nothing shipped
    assert main(["evaluate", "--model", "network3", "--simulate", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "shipped model 'network3' is not installed" in err
    assert main(["train", "--preset", "network1", "--data", str(tmp_path / "nope.zarr"),
                 "--out", str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["train", "--preset", "network1", "--on-the-fly", "--arch", "resnet",
                 "--padding", "same"]) == 2
    assert "--padding applies to --arch paper only" in capsys.readouterr().err


def test_evaluate_shows_progress_on_a_terminal_and_rounds_to_the_milliradian(
    capsys, trained, monkeypatch
):
    import re

    from napari_reflao.cli import _common

    monkeypatch.setattr(_common, "_on_terminal", lambda: True)
    argv = ["evaluate", "--model", f"{trained}/model", "--simulate", "12", "--batch-size", "4"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "evaluate: " in captured.err and "/12 [" in captured.err  # samples, on stderr
    lines = captured.out.splitlines()
    assert lines[0].endswith("in radians")
    for row in (ln.split() for ln in lines if ln.split()[:1] in (["exc"], ["det"])):
        assert all(re.fullmatch(r"\d+\.\d{3}|-", v) for v in row[1:]), row
    assert main([*argv, "--json"]) == 0  # --json: no bar
    assert capsys.readouterr().err == ""


def test_evaluate_simulate_renders_the_samples_the_validation_set_holds(capsys, trained):
    # --simulate renders batch by batch (for its progress bar): the same samples 0..N-1
    import torch

    from napari_reflao.evaluation import evaluate_model
    from napari_reflao.network import load_model
    from napari_reflao.training import SimulatorSource

    d = _json(capsys, ["evaluate", "--model", f"{trained}/model", "--simulate", "10",
                       "--batch-size", "4", "--seed", "3", "--json"])
    model, spec = load_model(f"{trained}/model")
    sim = SimulatorSource.from_optical_params(spec.optical_params, spec.kind, spec.n_modes,
                                              seed=3, val_size=10)
    sim.setup(torch.device("cpu"), 0, 1)
    report = evaluate_model(model, spec, sim.val_batches(4), batch_size=4, seed=3)
    assert d["mae_exc"] == pytest.approx(report.to_dict()["mae_exc"], rel=1e-6)
    assert d["mae_det"] == pytest.approx(report.to_dict()["mae_det"], rel=1e-6)


def _tiny_train(out, *extra):
    return ["train", "--preset", "network3", "--on-the-fly", *TINY, "--epochs", "1",
            "--steps-per-epoch", "1", "--val-size", "8", "--out", str(out), "--json", *extra]


def test_train_leaves_a_shared_folder_readable_under_the_umask(capsys, tmp_path):
    import os
    import stat

    old = os.umask(0o022)
    try:
        assert main(_tiny_train(tmp_path / "r")) == 0
    finally:
        os.umask(old)
    capsys.readouterr()

    def mode(p):
        return stat.S_IMODE(os.stat(p).st_mode)

    run = tmp_path / "r"
    assert mode(run) == 0o755 and mode(run / "model") == 0o755
    for f in ("checkpoint.safetensors", "history.json", "model/model.safetensors",
              "model/model.json"):
        assert mode(run / f) == 0o644, f


def test_train_on_a_full_disk_is_one_line_exit_2_and_keeps_the_last_model(capsys, tmp_path,
                                                                          monkeypatch):
    import errno
    import os

    from napari_reflao.network import load_model
    from napari_reflao.training import load_checkpoint

    run = tmp_path / "r"
    assert main(_tiny_train(run)) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}

    def full(fd):  # where a full disk shows (a write, or the flush to disk)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    assert main([*_tiny_train(run, "--resume"), "--epochs", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err, err
    assert "free disk space" in err and str(run) in err
    assert "/." not in err  # the file or model it could not write, not a temporary name
    monkeypatch.undo()
    load_model(run / "model")
    load_checkpoint(run)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_train_when_safetensors_reports_a_full_disk_is_exit_2(capsys, tmp_path, monkeypatch):
    # what safetensors' own writer raises on a full disk (today: an internal error, exit 1)
    import safetensors.torch
    from safetensors import SafetensorError

    def full(*a, **k):
        raise SafetensorError("Error while serializing: No space left on device (os error 28)")

    monkeypatch.setattr(safetensors.torch, "save_file", full)
    monkeypatch.setattr(safetensors.torch, "save", full)
    assert main(_tiny_train(tmp_path / "r")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err, err
