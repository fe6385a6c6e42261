import json

import pytest

from napari_reflao.cli import main
from napari_reflao.network import build_from_spec, save_model, spec_for_preset


@pytest.fixture(scope="module")
def untrained_network3(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "network3"
    spec = spec_for_preset("network3")
    save_model(build_from_spec(spec), spec, path)
    return path


def test_sensorless_correction_raises_the_two_photon_signal_on_the_simulated_rig(capsys):
    argv = ["correct", "--method", "sensorless", "--sample-seed", "3", "--rounds", "1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["measurements"] == 2 * 25 + 2  # modes 4..28, one round, plus the final check
    assert out["two_photon_after"] > out["two_photon_before"]
    assert len(out["correction_rad"]) == 28


def test_network_correction_runs_on_any_config_and_reports(untrained_network3, capsys):
    argv = ["correct", "--guide-star", "--model", str(untrained_network3), "--sample-seed", "1",
            "--z-offsets-um", "-2", "2", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["stacks_used"] == 2 and "strehl_after" in out


def test_network3_in_mirror_mode_is_refused(untrained_network3, capsys):
    assert main(["correct", "--model", str(untrained_network3)]) == 2
    assert "detection path only" in capsys.readouterr().err


def test_calibrate_matrix_needs_a_detection_network(tmp_path, capsys):
    spec = spec_for_preset("network2")
    save_model(build_from_spec(spec), spec, tmp_path / "n2")
    assert main(["calibrate", "matrix", "--model", str(tmp_path / "n2"), "-k", "30"]) == 2
    assert "detection-only network" in capsys.readouterr().err


def test_calibrate_matrix_writes_the_matrix_and_its_figure(untrained_network3, tmp_path, capsys):
    argv = ["calibrate", "matrix", "--model", str(untrained_network3), "-k", "30",
            "--out", str(tmp_path), "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["diagonal"]) == 28
    assert (tmp_path / "matrix.json").exists() and (tmp_path / "matrix.png").exists()
