"""The paper's figures (napari_reflao.figures) and the script that regenerates them (issue 17)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from napari_reflao.figures import (
    percentile_samples,
    predictions_figure,
    reflected_focus_figure,
)
from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams

ROOT = Path(__file__).resolve().parents[1]


def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels."""
    h, w = matplotlib.image.imread(path).shape[:2]
    return w, h


@pytest.fixture(scope="module")
def focus_cases(tmp_path_factory):
    small = ForwardModel(OpticalParams(pupil_size_px=64, camera_size_px=64),
                         Imperfections.none(), n_modes=15)
    path = tmp_path_factory.mktemp("focus") / "reflected-focus.png"
    cases = reflected_focus_figure(path, small)
    return path, {c.name: c for c in cases}


def test_reflected_focus_figure_is_a_png_of_seven_cases_by_three_planes(focus_cases):
    path, cases = focus_cases
    assert _png_size(path) == (1695, 820)
    assert list(cases) == ["unaberrated", "even_both_passes", "even_doubled_once",
                           "odd_both_passes", "odd_once", "layer_weak", "layer_strong"]
    assert all(c.stack.shape == (3, 64, 64) for c in cases.values())


def test_the_drawn_even_mode_doubles_and_the_drawn_odd_mode_cancels(focus_cases):
    _, c = focus_cases
    clean = c["unaberrated"].stack
    assert np.abs(c["odd_both_passes"].stack - clean).max() < 1e-9
    assert c["odd_both_passes"].difference < 1e-9
    assert c["odd_once"].difference > 0.1  # what cancelled was visible in one pass
    assert c["even_both_passes"].difference > 0.1
    assert np.abs(c["even_both_passes"].stack - c["even_doubled_once"].stack).max() < 1e-9


def test_the_drawn_layer_cancels_a_weak_odd_mode_but_not_a_strong_one(focus_cases):
    _, c = focus_cases
    assert c["layer_weak"].difference < 0.02
    assert c["layer_strong"].difference > 0.1


def test_reflected_focus_cases_refuse_modes_of_the_wrong_parity():
    with pytest.raises(ValueError, match="even m"):
        reflected_focus_figure("unused.png", even_mode=7)


def test_percentile_samples_are_real_samples_at_their_rank():
    mae = np.array([0.5, 0.1, 0.3, 0.2, 0.4])
    assert percentile_samples(mae, [0, 50, 100]) == [1, 2, 0]
    with pytest.raises(ValueError, match="percentiles"):
        percentile_samples(mae, [101])


def test_predictions_figure_draws_the_median_sample_and_a_perfect_network_has_no_error(tmp_path):
    rng = np.random.default_rng(0)
    n, j = 21, 15
    targets = rng.normal(0, 0.5, (n, 2, j))
    targets[:, :, 0] = 0.0
    noise = rng.normal(0, 1, (n, j)) * np.linspace(0.01, 0.3, n)[:, None]
    noise[:, 0] = 0.0
    guessing = {"exc": targets[:, 0] + noise, "det": targets[:, 1] - noise}
    perfect = {"exc": None, "det": targets[:, 1].copy()}
    path = tmp_path / "predictions.png"
    drawn = predictions_figure(path, {"noisy": (guessing, targets), "perfect": (perfect, targets)},
                               pupil_size_px=32)
    assert _png_size(path) == (1210, 675)  # 3 rows (noisy exc, det; perfect det) x 6 maps
    assert set(drawn) == {"noisy", "perfect"} and set(drawn["perfect"]) == {"det"}
    mae = np.abs(noise[:, 1:]).mean(axis=1)
    p10, p50, p90 = drawn["noisy"]["exc"]
    assert p50["mae_rad"] == pytest.approx(np.median(mae))
    assert p10["mae_rad"] < p50["mae_rad"] < p90["mae_rad"]
    assert all(d["mae_rad"] == 0.0 for d in drawn["perfect"]["det"])


# ------------------------------------------------------------------- the regenerating script


@pytest.fixture(scope="module")
def driver():
    spec = importlib.util.spec_from_file_location("paper_figures",
                                                  ROOT / "benchmarks" / "paper_figures.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["paper_figures"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop("paper_figures", None)


def test_the_script_skips_a_finished_step_and_force_redoes_it(driver, tmp_path):
    args = ["--only", "hybrid", "--out", str(tmp_path / "img"), "--results", str(tmp_path / "r")]
    png, timings = tmp_path / "img" / "hybrid.png", tmp_path / "r" / "timings.json"
    assert driver.run(args) == 0
    assert png.is_file()
    first = json.loads(timings.read_text())
    assert first["last_run"]["skipped"] == [] and first["steps_s"]["hybrid"] >= 0
    png.write_bytes(b"kept")  # a marker: a skipped step leaves its output alone
    assert driver.run(args) == 0
    assert png.read_bytes() == b"kept"
    second = json.loads(timings.read_text())
    assert second["last_run"]["skipped"] == ["hybrid"]
    assert second["steps_s"]["hybrid"] == first["steps_s"]["hybrid"]  # the time that made it
    assert driver.run([*args, "--force"]) == 0
    assert png.read_bytes() != b"kept" and _png_size(png)[0] > 100
    assert json.loads(timings.read_text())["last_run"]["skipped"] == []


def test_a_step_with_a_model_that_does_not_load_fails_naming_it(driver, tmp_path, capsys):
    args = ["--only", "histograms", "--models", "network2", "no-such-network",
            "--out", str(tmp_path / "img"), "--results", str(tmp_path / "r")]
    assert driver.run(args) == 1
    failed = json.loads((tmp_path / "r" / "timings.json").read_text())["last_run"]["failed"]
    assert "'no-such-network'" in failed["histograms"]
    assert "'network2'" not in failed["histograms"]
    assert "no-such-network" in capsys.readouterr().err
    assert not (tmp_path / "img" / "evaluation-network2.png").exists()  # nothing half-done


def test_the_histogram_figure_names_the_model_and_the_held_out_seed():
    from napari_reflao.evaluation import evaluate_predictions
    from napari_reflao.figures import histogram_figure

    t = np.random.default_rng(1).normal(size=(20, 2, 6))
    t[:, :, 0] = 0.0
    report = evaluate_predictions({"exc": None, "det": 0.9 * t[:, 1]}, t,
                                  info={"preset": "network3", "data": {"seed": 5000}})
    title = histogram_figure(report).get_suptitle()
    assert title.startswith("network3: 20 held-out samples, seed 5000")


def test_the_predictions_step_is_redone_when_a_network_joins(driver, tmp_path):
    base = ["--only", "predictions", "--predict-n", "4", "--out", str(tmp_path / "img"),
            "--results", str(tmp_path / "r")]
    timings = tmp_path / "r" / "timings.json"
    assert driver.run([*base, "--models", "network3"]) == 0
    assert driver.run([*base, "--models", "network3"]) == 0
    assert json.loads(timings.read_text())["last_run"]["skipped"] == ["predictions"]
    assert driver.run([*base, "--models", "network2", "network3"]) == 0
    assert json.loads(timings.read_text())["last_run"]["skipped"] == []
    drawn = json.loads((tmp_path / "r" / "predictions.json").read_text())["drawn"]
    assert set(drawn) == {"network2", "network3"} and set(drawn["network3"]) == {"det"}


def test_a_figure_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    import errno
    import os
    import stat

    from napari_reflao.figures import matrix_figure

    path = tmp_path / "matrix.png"
    old = os.umask(0o022)
    try:
        matrix_figure(np.eye(6), path)
    finally:
        os.umask(old)
    assert matplotlib.image.imread(path).shape[-1] in (3, 4)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    before = path.read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        matrix_figure(-np.eye(6), path)
    assert path.read_bytes() == before  # the previous figure kept, no torn file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["matrix.png"]
