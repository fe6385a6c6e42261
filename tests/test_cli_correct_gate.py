"""Issue 30 on the command line: refused before the SLM changes, exit 2, one line, no traceback.

Every test counts what ``reflao correct`` displayed (the Microscope's ``display`` calls with a
non-flat pattern) and snapped up to its refusal.
"""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from napari_reflao.cli import main


@pytest.fixture
def displayed(monkeypatch):
    """Every non-flat pattern the microscope is asked to display, and every stack it snaps."""
    from napari_reflao.acquisition import Microscope

    record = {"patterns": [], "stacks": 0}
    display, snap = Microscope.display, Microscope.snap_stack

    def counting_display(self, exc_rad, det_rad):
        if any(c is not None and np.any(np.asarray(c)) for c in (exc_rad, det_rad)):
            record["patterns"].append(exc_rad)
        display(self, exc_rad, det_rad)

    def counting_snap(self):
        record["stacks"] += 1
        return snap(self)

    monkeypatch.setattr(Microscope, "display", counting_display)
    monkeypatch.setattr(Microscope, "snap_stack", counting_snap)
    return record


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("reflao correct: error: "), err
    assert "Traceback" not in err and "internal error" not in err
    for w in words:
        assert w in err, err
    return err


def _matrix_file(tmp_path, m, name="m.json"):
    p = tmp_path / name
    p.write_text(json.dumps({"kind": "napari-reflao correspondence matrix", "J": len(m),
                             "matrix": np.asarray(m).tolist()}))
    return p


@pytest.mark.parametrize("scale", [1e-9, 0.0], ids=["1e-9 I", "zeros"])
def test_a_near_singular_matrix_is_refused_before_the_rig_opens(tmp_path, capsys, displayed,
                                                                 scale):
    p = _matrix_file(tmp_path, scale * np.eye(28))
    for method in ("network", "hybrid"):
        argv = ["correct", "--guide-star", "--method", method, "--mapping", "matrix",
                "--matrix", str(p), "--json"]
        assert main(argv) == 2
        _one_line_error(capsys, "m.json")
    assert displayed == {"patterns": [], "stacks": 0}


def test_a_deeply_nested_matrix_file_is_one_line_exit_2(tmp_path, capsys, displayed):
    p = tmp_path / "deep.json"
    p.write_text('{"matrix": ' + "[" * 100_000 + "]" * 100_000 + "}")
    argv = ["correct", "--guide-star", "--mapping", "matrix", "--matrix", str(p)]
    assert main(argv) == 2
    _one_line_error(capsys, "deep.json", "nested deeper")
    assert displayed["stacks"] == 0


def test_matrix_without_the_matrix_mapping_is_refused(tmp_path, capsys, displayed):
    p = _matrix_file(tmp_path, np.eye(28))
    assert main(["correct", "--guide-star", "--matrix", str(p)]) == 2
    _one_line_error(capsys, "--matrix", "--mapping matrix")
    assert main(["correct", "--matrix", str(p)]) == 2  # mirror mode maps nothing
    _one_line_error(capsys, "--matrix")
    assert main(["correct", "--guide-star", "--mapping", "matrix"]) == 2
    _one_line_error(capsys, "--matrix FILE")
    assert displayed["stacks"] == 0


def _network_says(monkeypatch, exc=0.0, sigma=None):
    """The network's prediction (Z5 = ``exc`` rad) and, if given, its per-mode sigma."""
    import napari_reflao.network

    def predict(net, spec, stacks, **kwargs):
        c = np.zeros((len(stacks), spec.n_modes))
        c[:, 4] = exc
        out = {"exc": c, "det": c.copy()}
        if sigma is not None:
            out["exc_sigma"] = out["det_sigma"] = np.full_like(c, sigma)
        return out

    monkeypatch.setattr(napari_reflao.network, "predict", predict)


def test_nan_sigmas_are_refused_before_the_slm_changes(monkeypatch, capsys, displayed):
    _network_says(monkeypatch, exc=0.3, sigma=np.nan)  # a head with a zero feature std
    assert main(["correct", "--no-refine", "--json"]) == 2
    _one_line_error(capsys, "refused before the SLM", "sigmas", "--no-uncertainty-gate")
    assert displayed["patterns"] == [] and displayed["stacks"] == 1
    # with the gate off the sigmas are unused: applied, and the JSON (strict) says null
    assert main(["correct", "--no-refine", "--no-uncertainty-gate", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["exc_sigma_rad"][4] is None and out["correction_rad"][4] == pytest.approx(-0.3)


def test_a_model_output_of_1e4_rad_is_refused_before_the_slm_changes(monkeypatch, capsys,
                                                                      displayed):
    _network_says(monkeypatch, exc=1e4)
    assert main(["correct", "--no-refine", "--json"]) == 2
    _one_line_error(capsys, "refused before the SLM", "Z5", "8 rad a mode", "output layer")
    assert displayed["patterns"] == []


@pytest.mark.parametrize("argv", [["--rounds", "0"], ["--max-frames", "11"]])
def test_hybrid_arguments_below_what_the_search_needs_fail_in_the_parser(capsys, displayed, argv):
    assert main(["correct", "--method", "hybrid", *argv]) == 2
    err = capsys.readouterr().err
    assert "must be >=" in err and err.count("\n") == 1
    assert displayed == {"patterns": [], "stacks": 0}


def test_a_budget_the_parser_allows_but_the_run_cannot_hold_is_refused_before_a_frame(
        capsys, displayed):
    # 20 frames hold the model search's round (and the diversity search's, 12), not the
    # curvature search's (21)
    assert main(["correct", "--method", "hybrid", "--max-frames", "20", "--no-refine"]) == 2
    _one_line_error(capsys, "max_frames=20", "at least 21")
    assert displayed == {"patterns": [], "stacks": 0}
    assert main(["correct", "--method", "hybrid", "--guide-star", "--max-frames", "31"]) == 2
    _one_line_error(capsys, "at least 32")
    assert displayed == {"patterns": [], "stacks": 0}


# ----------------------------------------------------------------------------- matrix.json (E)
def test_calibrate_matrix_keeps_the_previous_matrix_on_a_full_disk(tmp_path, monkeypatch,
                                                                    capsys):
    argv = ["calibrate", "matrix", "--model", "network3", "-k", "30", "--out", str(tmp_path)]
    assert main(argv) == 0
    capsys.readouterr()
    path = tmp_path / "matrix.json"
    before = path.read_bytes()

    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    assert main([*argv, "-k", "40"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "matrix.json" in err and "free disk space" in err, err
    assert "::" not in err  # issue 30: "No space left on device::", no path named
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert path.read_bytes() == before  # the previous, valid matrix, whole
    assert sorted(q.name for q in tmp_path.iterdir()) == ["matrix.json", "matrix.png"]


def test_calibrate_matrix_does_not_overwrite_a_matrix_with_a_near_singular_one(
        tmp_path, monkeypatch, capsys):
    import napari_reflao.correction as correction

    good = _matrix_file(tmp_path, np.diag(np.where(np.arange(28) % 2, 1.0, -1.0)),
                        "matrix.json")
    before = good.read_bytes()

    def singular(mic, predict, k, **kwargs):
        return np.zeros((28, 28)), None, None

    monkeypatch.setattr(correction, "measure_correspondence", singular)
    argv = ["calibrate", "matrix", "--model", "network3", "-k", "30", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "all zeros" in err and "not written" in err, err
    assert good.read_bytes() == before
