import json

import numpy as np

from napari_reflao.cli import main


def test_stack_writes_a_figure_and_a_physical_summary(tmp_path, capsys):
    assert main(["stack", "--seed", "3", "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0 < out["strehl"] < 1 and 0 < out["two_photon_signal"] < 1
    assert out["two_photon_signal"] < out["strehl"]  # 2p loses more than the on-axis peak
    stack = np.load(tmp_path / "stack.npy")
    assert stack.shape == (3, 192, 192) and stack.dtype == np.uint8
    assert (tmp_path / "stack.png").stat().st_size > 10_000


def test_stack_without_aberration_is_diffraction_limited(tmp_path, capsys):
    assert main(["stack", "--scale", "0", "--ideal", "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # the layer propagation with a zero layer is the identity up to the periodic-grid wrap (1e-6)
    assert abs(out["strehl"] - 1) < 1e-5 and abs(out["two_photon_signal"] - 1) < 1e-5


def test_stack_refuses_a_negative_seed(tmp_path, capsys):
    assert main(["stack", "--seed", "-1", "--out", str(tmp_path)]) == 2
    assert "seed" in capsys.readouterr().err
