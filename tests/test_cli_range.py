"""``reflao simulate / train / evaluate`` over a range of strengths and spectra (in-process)."""

from __future__ import annotations

import json

import pytest

from napari_reflao.cli import main
from napari_reflao.datasets import Draw, open_store

TINY = ["--camera-size", "32", "--pupil-size", "32", "--modes", "6"]
RANGE = ["--strength", "log-uniform:0.05:0.3", "--spectra", "smooth,tissue", "--near-zero",
         "0.2"]


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_simulate_records_the_range_draw_in_the_store(capsys, tmp_path):
    out = tmp_path / "range.zarr"
    _json(capsys, ["simulate", "--kind", "coupled", "-n", "8", "--out", str(out), *TINY,
                   *RANGE, "--json"])
    store = open_store(out)
    assert store.draw == Draw.parse("log-uniform:0.05:0.3", "smooth,tissue", near_zero=0.2)
    assert store.attrs["draw"]["spectra"] == ["smooth", "tissue"]


def test_a_range_model_is_trained_on_the_fly_and_evaluated_by_strength_and_spectrum(
    capsys, tmp_path
):
    run = tmp_path / "run"
    _json(capsys, ["train", "--preset", "network3", "--on-the-fly", *TINY, *RANGE,
                   "--padding", "same", "--batch-size", "8", "--device", "cpu", "--epochs",
                   "1", "--steps-per-epoch", "1", "--val-size", "8", "--out", str(run),
                   "--json"])
    spec = json.loads((run / "model" / "model.json").read_text())
    assert spec["optical_params"]["draw"]["strength"] == "log-uniform"  # in model.json
    # --simulate draws the model's recorded range, and the report is stratified
    d = _json(capsys, ["evaluate", "--model", str(run / "model"), "--simulate", "24", "--json"])
    assert d["info"]["data"]["draw"]["spectra"] == ["smooth", "tissue"]
    assert set(d["strata_det"]["spectrum"]) <= {"smooth", "tissue"}
    assert sum(st["n"] for st in d["strata_det"]["rms"]) == 24
    assert "mae_det_rms_0-0.25" in d and "random_pairing_mae_det_rms_0-0.25" in d
    # ... or another draw, asked for on the command line
    d = _json(capsys, ["evaluate", "--model", str(run / "model"), "--simulate", "8",
                       "--strength", "fixed:0.6", "--spectra", "recipe", "--json"])
    assert [st["low_rad"] for st in d["strata_det"]["rms"]] == [0.5]
    assert list(d["strata_det"]["spectrum"]) == ["recipe"]
    main(["evaluate", "--model", str(run / "model"), "--simulate", "8"])
    text = capsys.readouterr().out
    assert "strata of det, by target RMS" in text and "smooth" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--preset", "network3", "--data", "x.zarr", "--strength", "fixed:1"],
         "only with --on-the-fly"),
        (["evaluate", "--model", "network3", "--data", "x.zarr", "--strength", "fixed:1"],
         "only with --simulate"),
        (["simulate", "--kind", "detection", "-n", "4", "--out", "OUT", "--spectra", "smooth"],
         "need --strength"),
        (["simulate", "--kind", "detection", "-n", "4", "--out", "OUT", "--strength",
          "log-uniform:2:1"], "0 < low <= high"),
        (["simulate", "--kind", "detection", "-n", "6", "--out", "OUT", *TINY, "--modes", "8",
          "--strength", "fixed:6", "--spectra", "recipe"], "use a pupil grid of"),
        (["train", "--preset", "network3", "--on-the-fly", *TINY, "--modes", "8",
          "--strength", "fixed:6",
          "--spectra", "recipe", "--device", "cpu", "--epochs", "1", "--steps-per-epoch", "1",
          "--val-size", "4", "--out", "OUT"], "samples of the stream"),
    ],
)
def test_range_options_are_refused_where_they_do_not_apply(capsys, tmp_path, argv, message):
    argv = [str(tmp_path / "o") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
