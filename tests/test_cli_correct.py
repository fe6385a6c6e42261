"""``reflao correct`` and ``reflao calibrate`` on the simulated rig, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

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


def test_calibrate_matrix_writes_the_matrix_and_its_figure(tmp_path, capsys):
    # the shipped network3: an untrained one reads a near-singular matrix, refused (issue 30)
    argv = ["calibrate", "matrix", "--model", "network3", "-k", "30",
            "--out", str(tmp_path), "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["diagonal"]) == 28
    assert (tmp_path / "matrix.json").exists() and (tmp_path / "matrix.png").exists()


# ----------------------------------------------------------------------------- the sample
@pytest.fixture(scope="module")
def untrained_network2(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "network2"
    spec = spec_for_preset("network2")
    save_model(build_from_spec(spec), spec, path)
    return path


def test_correct_without_a_sample_puts_the_demos_sample_on_an_empty_bench(
    untrained_network3, capsys
):
    # the default config's bench holds no aberration: correcting it could only make it worse
    argv = ["correct", "--guide-star", "--model", str(untrained_network3)]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sample"] == {"source": "default", "seed": 0, "scale": 0.25,
                             "layer_distance_um": 500.0, "reflector": "Beads in agarose"}
    assert out["strehl_before"] < 0.2  # the demo's layer: 1.5 rad RMS
    assert main(argv) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("sample: the bench held no aberration, so the demo's sample was put "
                            "on it: a layer 500 um above guide stars and beads in agarose, "
                            "recipe x 0.25, seed 0")


def test_correct_keeps_an_aberration_the_config_put_on_the_bench(
    untrained_network3, tmp_path, capsys
):
    cfg = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
    text = cfg.read_text() + "#py Property,Bench,AberrationScale,0.1\n"
    (tmp_path / "aberrated.cfg").write_text(text)
    argv = ["correct", "--guide-star", "--model", str(untrained_network3), "--config",
            str(tmp_path / "aberrated.cfg"), "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sample"]["source"] == "bench" and out["strehl_before"] < 0.95


def test_sample_options_need_the_simulated_rig(capsys, monkeypatch):
    from napari_reflao.cli import _correction

    monkeypatch.setattr(_correction, "_bench_or_none", lambda mic: None)  # as on a real rig
    assert main(["correct", "--sample-scale", "0.1"]) == 2
    assert "--sample-seed and --sample-scale need the simulated rig" in capsys.readouterr().err
    assert main(["correct", "--method", "sensorless", "--revert-if-worse"]) == 2
    assert "--revert-if-worse applies to --method network" in capsys.readouterr().err


# ----------------------------------------------------------------------------- worse: said, undone
def _growing_predictions(monkeypatch) -> list:
    """A network whose predicted aberration grows with every stack: 0.1, 0.2... rad of Z5.

    (The tests that use it judge the network's own estimate: they pass --no-refine.)
    """
    import numpy as np

    import napari_reflao.network
    from napari_reflao.acquisition import Microscope

    calls: list[int] = []

    def predict(net, spec, stacks, **kwargs):
        calls.append(len(stacks))
        c = np.zeros((len(stacks), spec.n_modes))
        c[:, 4] = 0.1 * len(calls)
        return {"exc": c, "det": c.copy()}

    displayed: list = []
    original = Microscope.display

    def display(self, exc_rad, det_rad):
        displayed.append(None if exc_rad is None else np.array(exc_rad, dtype=float))
        original(self, exc_rad, det_rad)

    monkeypatch.setattr(napari_reflao.network, "predict", predict)
    monkeypatch.setattr(Microscope, "display", display)
    return displayed


def test_a_correction_the_stacks_say_made_things_worse_is_reported(
    untrained_network2, monkeypatch, capsys
):
    _growing_predictions(monkeypatch)
    argv = ["correct", "--no-refine", "--model", str(untrained_network2), "--sample-scale", "0",
            "--json"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["predicted_residual_before_rad"] == pytest.approx(0.1)
    assert out["predicted_residual_after_rad"] == pytest.approx(0.2)
    assert out["check_stacks"] == 1 and out["reverted"] is False
    grew, truth = out["warnings"]
    assert grew.startswith("the predicted residual grew from 0.100 to 0.200 rad RMS")
    assert "it stays on the SLM (--revert-if-worse takes such a correction off)" in grew
    assert "true optics say the correction (displayed) lowers the Strehl ratio from 1.000" in truth
    assert out["strehl_after"] < out["strehl_before"]
    # on stderr too, one line each, whatever the output format
    assert captured.err.count("reflao correct: warning: ") == 2


def test_revert_if_worse_puts_back_what_the_slm_showed(untrained_network2, monkeypatch, capsys):
    import numpy as np

    displayed = _growing_predictions(monkeypatch)
    argv = ["correct", "--no-refine", "--model", str(untrained_network2), "--sample-scale", "0",
            "--revert-if-worse"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "correction (network) computed, then taken off the SLM again:" in captured.out
    assert "predicted residual 0.100 -> 0.200 rad RMS (from the reflected stacks)" in captured.out
    assert "it is taken off again (--revert-if-worse)" in captured.err
    corrected = [c for c in displayed if c is not None and np.any(c)]
    assert corrected and corrected[0][4] == pytest.approx(-0.1)  # applied, then...
    assert not np.any(displayed[-1])  # ... the flat SLM it started from, shown again


def test_a_correction_that_helps_is_kept_without_warnings(untrained_network2, monkeypatch,
                                                          capsys):
    import numpy as np

    import napari_reflao.network

    residuals = iter([0.3, 0.05])  # what the stacks show before and after the correction

    def predict(net, spec, stacks, **kwargs):
        c = np.zeros((len(stacks), spec.n_modes))
        c[:, 4] = next(residuals)
        return {"exc": c, "det": c.copy()}

    monkeypatch.setattr(napari_reflao.network, "predict", predict)
    argv = ["correct", "--no-refine", "--model", str(untrained_network2), "--revert-if-worse",
            "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["predicted_residual_before_rad"] == pytest.approx(0.3)
    assert out["predicted_residual_after_rad"] == pytest.approx(0.05)
    assert out["reverted"] is False and not any("residual" in w for w in out["warnings"])


# ----------------------------------------------------------------------------- calibrate output
def test_calibrate_centre_prints_pixels_to_a_tenth_with_units():
    import argparse

    from napari_reflao.cli._correction import _calibration_text

    out = {"half": "exc", "centre_px": (471.84131231581426, 583.7410194503656),
           "moved_px": (-8.158687684185743, 7.741019450365622), "asymmetry_before": 0.30123,
           "asymmetry_after": 0.19687, "stacks_used": 38, "elapsed_s": 13.04}
    text = _calibration_text(argparse.Namespace(what="centre"), out)
    assert text.splitlines() == [
        "SLM centring of the excitation half: 38 focus stacks, 13.0 s",
        "  pupil centre  x 471.8 px, y 583.7 px (SLM pixels in the half's window; set on the "
        "SLM device)",
        "  moved by      x -8.2 px, y +7.7 px",
        "  asymmetry     0.301 -> 0.197 (of the in-focus image; 0 = point-symmetric)",
    ]


def test_calibrate_matrix_rounds_the_diagonal_and_shows_progress_on_a_terminal(
    tmp_path, capsys, monkeypatch
):
    from napari_reflao.cli import _common

    monkeypatch.setattr(_common, "_on_terminal", lambda: True)
    argv = ["calibrate", "matrix", "--model", "network3", "-k", "30",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "matrix: " in captured.err and "/30 [" in captured.err  # stacks, on stderr
    lines = captured.out.splitlines()
    assert lines[0].startswith("correspondence matrix from 30 excitation modulations read by")
    assert lines[1] == f"  matrix        {tmp_path / 'matrix.json'}"
    values = " ".join(lines[4:]).split()
    assert len(values) == 27 and all(len(v.split(".")[1]) == 2 for v in values)


# ----------------------------------------------------------------------------- issue 16
def _config_without_two_photon(tmp_path: Path) -> Path:
    cfg = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
    lines = [ln for ln in cfg.read_text().splitlines() if "TwoPhoton" not in ln]
    path = tmp_path / "no_two_photon.cfg"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_mirror_mode_applies_only_the_even_modes_and_says_which_it_left(
    untrained_network2, capsys
):
    from napari_reflao.optics import parity_vector

    argv = ["correct", "--model", str(untrained_network2), "--sample-seed", "2"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    odd = [j for j in range(2, 29) if parity_vector(28)[j - 1] < 0]
    assert out["left_alone"] == odd
    assert all(out["correction_rad"][j - 1] == 0.0 for j in odd)  # it started from a flat SLM
    assert (out["camera_frames"], out["two_photon_frames"]) == (6, 0)  # the stack + its check
    assert main([*argv, "--all-modes", "--json"]) == 0
    assert "left_alone" not in json.loads(capsys.readouterr().out)
    assert main(argv) == 0
    assert "left alone (a reflected stack cannot see them" in capsys.readouterr().out


def test_sensorless_correction_runs_on_the_detectors_frames_and_counts_them(capsys):
    argv = ["correct", "--method", "sensorless", "--sample-seed", "3", "--rounds", "1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["two_photon_detector"] == "TwoPhoton"
    assert out["two_photon_frames"] == out["measurements"] and out["camera_frames"] == 0
    # 100 ms two-photon frames and a 10 ms settle for each SLM setting
    assert out["rig_time_s"] == pytest.approx(out["measurements"] * 0.11, rel=0.05)


def test_sensorless_and_hybrid_need_a_two_photon_detector(tmp_path, capsys):
    cfg = _config_without_two_photon(tmp_path)
    for method in ("sensorless", "hybrid"):
        assert main(["correct", "--method", method, "--config", str(cfg)]) == 2
        assert "needs a two-photon detector in the config" in capsys.readouterr().err


def test_the_hybrid_with_the_shipped_network_corrects_what_a_mirror_hides(capsys):
    argv = ["correct", "--method", "hybrid", "--sample-seed", "0", "--search", "curvature",
            "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["search"] == "curvature"
    assert out["two_photon_after"] > 0.8 > out["two_photon_before"]
    assert out["frames"] <= 45 and out["camera_frames"] == 6  # one stack per network shot
    assert out["two_photon_frames"] == out["measurements"] + 2  # the search and two guards
    assert out["search_modes"] == [7, 8, 9, 10, 16, 17, 18, 19, 20, 21]
    assert out["rig_time_s"] > 0.1 * out["two_photon_frames"]


def test_the_guide_star_hybrid_is_a_watched_loop_then_a_search_and_counts_both(capsys):
    argv = ["correct", "--guide-star", "--method", "hybrid", "--sample-seed", "3",
            "--closed-loop", "2", "--rounds", "2", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["two_photon_after"] > 0.8 > out["two_photon_before"]
    assert out["search_modes"] == list(range(4, 22))
    assert 1 <= out["iterations"] <= 2 and out["camera_frames"] == 9 * out["stacks_used"] // 3
    # the loop's checks (one before, one per update) and the search's frames, nothing else
    assert out["two_photon_frames"] == (len(out["signal_history"]) + (out["stopped_by"] == "signal")
                                        + out["measurements"])
    h = out["metric_history"]
    assert h[: len(out["signal_history"])] == out["signal_history"] and h[-1] >= h[0]


def test_the_guide_star_hybrid_keeps_to_a_frame_budget_and_says_so_in_text(capsys):
    argv = ["correct", "--guide-star", "--method", "hybrid", "--sample-seed", "3",
            "--max-frames", "40"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "searched on the two-photon signal: Z4-Z21" in text
    assert "two-photon signal over the search: " in text
    assert main([*argv[:-1], "20"]) == 2
    assert "give at least 32" in capsys.readouterr().err


def test_the_guide_star_hybrid_with_the_diversity_search_fits_every_mode_in_its_budget(capsys):
    argv = ["correct", "--guide-star", "--method", "hybrid", "--sample-seed", "3",
            "--search", "diversity", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["two_photon_after"] > 0.8 > out["two_photon_before"]
    assert out["search"] == "diversity" and out["search_modes"] == list(range(4, 29))
    assert out["frames"] <= 45 and out["measurements"] >= 4
    assert 1 <= out["iterations"] <= 2  # two network updates leave the fit its frames
    h = out["metric_history"]
    assert h[-1] >= h[0]


def test_the_mirror_hybrid_with_a_curvature_round_then_diversity_keeps_to_its_budget(capsys):
    argv = ["correct", "--method", "hybrid", "--sample-seed", "0", "--search",
            "curvature+diversity", "--max-frames", "30", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["two_photon_after"] > out["two_photon_before"]
    assert out["frames"] <= 30 and out["search"] == "curvature+diversity"
    assert out["search_modes"] == [7, 8, 9, 10, 16, 17, 18, 19, 20, 21]  # the curvature round's
    assert out["measurements"] >= 13 + 4


def test_min_gain_is_refused_where_it_would_do_nothing(capsys):
    assert main(["correct", "--method", "hybrid", "--min-gain", "0.02"]) == 2
    assert "--min-gain ends the curvature search of --method hybrid --guide-star" in (
        capsys.readouterr().err)
    argv = ["correct", "--guide-star", "--method", "hybrid", "--sample-seed", "3",
            "--closed-loop", "1", "--rounds", "6", "--min-gain", "0.02", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["measurements"] < 1 + 6 * (18 + 2)  # stopped before its sixth round
    assert out["two_photon_after"] > out["two_photon_before"]


def test_a_closed_loop_watching_the_signal_counts_its_frames_and_never_keeps_a_drop(capsys):
    argv = ["correct", "--guide-star", "--sample-seed", "2", "--closed-loop", "2",
            "--watch-signal", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    h = out["signal_history"]
    assert len(h) == out["iterations"] + 1 and h == sorted(h)
    assert out["two_photon_frames"] == out["signal_measurements"] >= 2
    assert out["stopped_by"] in ("iterations", "signal")  # with a signal, the signal decides
    assert out["two_photon_after"] >= out["two_photon_before"]


def test_a_watched_loop_says_what_it_measured_in_text_too(capsys):
    argv = ["correct", "--guide-star", "--sample-seed", "2", "--closed-loop", "2",
            "--watch-signal"]
    assert main(argv) == 0
    assert "two-photon signal watched: " in capsys.readouterr().out


def test_watch_signal_is_for_a_closed_loop_on_a_rig_with_a_two_photon_detector(tmp_path,
                                                                                capsys):
    assert main(["correct", "--watch-signal"]) == 2
    assert "--watch-signal watches a closed loop" in capsys.readouterr().err
    cfg = _config_without_two_photon(tmp_path)
    assert main(["correct", "--closed-loop", "2", "--watch-signal", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "--watch-signal needs a two-photon detector in the config" in err
    assert "without one leave out --watch-signal" in err


def test_the_hybrid_reports_its_uncertainty_gate_and_honours_turning_it_off(capsys):
    argv = ["correct", "--method", "hybrid", "--sample-seed", "0", "--json"]
    assert main(argv) == 0
    gated = json.loads(capsys.readouterr().out)
    assert gated["uncertainty_threshold"] == 1.0
    assert set(gated["uncertain_modes"]) <= set(gated["network_modes"])
    assert len(gated["exc_sigma_rad"]) == 28
    assert main([*argv, "--no-uncertainty-gate"]) == 0
    free = json.loads(capsys.readouterr().out)
    assert free["uncertainty_threshold"] is None
    assert free["uncertain_modes"] == [] and free["uncertain_modes_det"] == []


def test_sensorless_refuses_the_uncertainty_gate_options(capsys):
    for extra in (["--no-uncertainty-gate"], ["--uncertainty-threshold", "2"]):
        assert main(["correct", "--method", "sensorless", *extra]) == 2
        assert "--method sensorless uses no network: leave them out" in capsys.readouterr().err


def test_correct_refines_the_network_estimate_by_default_and_not_with_no_refine(capsys):
    argv = ["correct", "--guide-star", "--sample-seed", "3", "--sample-scale", "0.17",
            "--z-offsets-um", "-2", "0", "2", "--json"]
    assert main(argv) == 0
    refined = json.loads(capsys.readouterr().out)
    assert main([*argv, "--no-refine"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert refined["refined"] is True and alone["refined"] is False
    fit = refined["refinement"]
    assert fit["reduced_chi2"] < fit["start_reduced_chi2"] and fit["seen_modes"]
    # the same frames, a better focus (the bench's true optics)
    assert refined["camera_frames"] == alone["camera_frames"]
    assert refined["two_photon_after"] > alone["two_photon_after"]


def test_refine_is_refused_where_no_network_estimates(capsys):
    assert main(["correct", "--method", "sensorless", "--refine"]) == 2
    assert "--method sensorless uses no network" in capsys.readouterr().err
