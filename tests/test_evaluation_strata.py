"""Stratified evaluation: the MAE per strength bin and per spectrum, with their chance levels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from napari_reflao.datasets import Draw, draw_modulations, draw_spectra
from napari_reflao.evaluation import RMS_BINS_RAD, evaluate_predictions

RANGE = Draw.parse("log-uniform:0.05:3", "recipe,smooth,tissue", near_zero=0.15)


def _data(n: int = 600):
    t = draw_modulations("detection", 4, 0, n, 12, draw=RANGE).astype(np.float32)
    return t, draw_spectra("detection", 4, 0, n, 12, draw=RANGE)


def test_strata_partition_the_samples_and_perfect_predictions_score_zero_in_each():
    t, names = _data()
    report = evaluate_predictions({"exc": None, "det": t[:, 1]}, t, spectra=names)
    strata = report.det.strata
    assert sum(st["n"] for st in strata["rms"]) == len(t)
    assert sum(st["n"] for st in strata["spectrum"].values()) == len(t)
    assert [st["low_rad"] for st in strata["rms"]] == list(RMS_BINS_RAD[:-1])  # none above 3
    assert all(st["mae"] == 0 for st in strata["rms"])
    assert all(st["random_pairing_mae"] > 0 for st in strata["rms"])
    assert set(strata["spectrum"]) == {"recipe", "smooth", "tissue"}


def test_each_stratum_reports_the_error_of_its_own_samples():
    t, names = _data()
    pred = t[:, 1].copy()
    pred[names[:, 1] == "recipe"] = 0.0  # right on smooth and tissue, nothing on the recipe
    report = evaluate_predictions({"exc": None, "det": pred}, t, spectra=names)
    sp = report.det.strata["spectrum"]
    assert sp["smooth"]["mae"] == 0 and sp["tissue"]["mae"] == 0
    assert sp["recipe"]["mae"] == pytest.approx(sp["recipe"]["zero_prediction_mae"])
    # the strength bins: the zero prediction of a bin grows with the bin
    zero = [st["zero_prediction_mae"] for st in report.det.strata["rms"]]
    assert zero == sorted(zero)
    rms = np.sqrt((t[:, 1, 1:] ** 2).sum(1))
    members = (rms >= 0.5) & (rms < 1.0)
    st = next(s for s in report.det.strata["rms"] if s["low_rad"] == 0.5)
    err = np.abs(pred[members, 1:] - t[members, 1, 1:]).mean(1)
    assert st["n"] == members.sum() and st["mae"] == pytest.approx(err.mean())
    assert st["median_mae"] == pytest.approx(np.median(err))


def test_random_pairing_within_a_stratum_is_the_chance_level_of_that_strength():
    t, names = _data(2000)
    report = evaluate_predictions({"exc": None, "det": t[:, 1]}, t, spectra=names)
    by = report.det.strata["rms"]
    # a plausible prediction of the right strength, paired with another sample of that strength
    # errs about as much as predicting nothing (the same norm, independent directions)
    for st in by[1:]:
        assert st["zero_prediction_mae"] < st["random_pairing_mae"] < 2 * st["zero_prediction_mae"]
    # globally paired, a weak sample would be compared with strong targets: much larger
    weak = by[0]
    assert weak["random_pairing_mae"] < 0.5 * report.det.random_pairing_mae.mean()


def test_the_json_has_flat_keys_per_bin_and_spectrum():
    t, names = _data()
    d = evaluate_predictions({"exc": None, "det": t[:, 1] * 0.9}, t, spectra=names).to_dict()
    json.dumps(d, allow_nan=False)
    for key in ("mae_det_rms_0-0.25", "mae_det_rms_2.2-3", "random_pairing_mae_det_rms_1-1.5",
                "zero_prediction_mae_det_rms_0.5-1", "n_det_rms_1.5-2.2",
                "mae_det_spectrum_smooth", "median_mae_det_spectrum_tissue"):
        assert key in d, key
    assert d["mae_det_rms_2.2-3"] > d["mae_det_rms_0-0.25"]  # 10 % of a larger vector
    assert d["strata_exc"] is None and d["rms_bins_rad"] == list(RMS_BINS_RAD)
    # targets above the last edge fall into an open bin; unknown spectra give no spectrum strata
    d2 = evaluate_predictions({"exc": None, "det": t[:, 1] * 3}, t * 3).to_dict()
    assert "mae_det_rms_3-inf" in d2 and not d2["strata_det"]["spectrum"]


def test_bad_bins_and_spectra_are_refused():
    t, names = _data(10)
    with pytest.raises(ValueError, match="increase from 0"):
        evaluate_predictions({"det": t[:, 1]}, t, rms_bins_rad=(0.1, 1.0))
    with pytest.raises(ValueError, match="increase from 0"):
        evaluate_predictions({"det": t[:, 1]}, t, rms_bins_rad=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="spectra must have shape"):
        evaluate_predictions({"det": t[:, 1]}, t, spectra=names[:5])
