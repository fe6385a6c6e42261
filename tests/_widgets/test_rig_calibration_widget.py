"""The Calibration widget's rig profile: fitted on the simulated bench made a drawn rig, shown as
a table, written beside the config only when it explains held-out patterns better (issue 26)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from napari_reflao._widgets import CalibrationWidget
from napari_reflao.optics import OpticalParams, RigProfile

J = 15
MODES = (4, 5, 6, 7)  # a shorter designed set than the default: a faster test
FIT = ["det_registration.shift_x", "exc_registration.rotation_deg", "defocus_planes_rad[2]",
       "return_static_rad[Z5]"]
QUICK = {"modes": MODES, "n_modes": J, "fit": FIT, "n_heldout": 4}


def _drawn_rig(tmp_path):
    start = RigProfile.typical()
    truth = start.with_values({
        "det_registration.shift_x": start.value("det_registration.shift_x") + 0.04,
        "exc_registration.rotation_deg": 2.0,
        "defocus_planes_rad[2]": 2.2,
        "return_static_rad[Z5]": 0.25,
    })
    return replace(truth, params=OpticalParams()).save(tmp_path / "truth.rig.json")


def test_the_rig_is_calibrated_shown_and_written_beside_the_config(
        sim_core, qtbot, wait_idle, errors, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a shipped config: its profile goes to out/calibration/
    sim_core.setProperty("Bench", "RigProfile", str(_drawn_rig(tmp_path)))
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    before = np.zeros(len(w.rig.exc_rad))
    before[4] = 0.3
    w.rig.display(before, None)
    target = w.profile_path()
    assert (tmp_path / target).resolve() == (tmp_path / "out" / "calibration" /
                                             "reflao_sim.rig.json")
    lines: list[str] = []
    w.runner._relay.progress.connect(lambda v: lines.append(str(v)))
    w.calibrate_rig(**QUICK)
    wait_idle(w, 600_000)
    assert not errors
    out = w.rig_result
    assert out is not None and out.improved
    assert any(line.startswith("pattern") for line in lines)  # progress lines came
    assert w.rig_table.rowCount() == len(FIT)
    assert sorted(w.rig_table.item(i, 0).text().split(" ")[0] for i in range(len(FIT))) == \
        sorted(FIT)
    assert w.rig_written is not None and w.rig_written.resolve() == (tmp_path / target).resolve()
    written = RigProfile.load(w.rig_written)
    assert written.value("exc_registration.rotation_deg") == \
        out.profile.value("exc_registration.rotation_deg")
    text = w.rig_status.text()
    assert "<b>written</b>" in text and "held-out reduced chi-square" in text, text
    # the written values are the fit's with its 64 px grid's bias taken out (128 px profile)
    assert "the fit grid's bias taken out of 4 parameters" in text and "128 px" in text, text
    assert "stacks" in w.rig_status.toolTip() and "not identified" in w.rig_status.toolTip()
    np.testing.assert_allclose(w.rig.exc_rad, before)  # the SLM shows what it showed before


def test_a_profile_no_better_than_the_start_is_not_written(
        sim_core, qtbot, wait_idle, errors, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sim_core.setProperty("Bench", "RigProfile", str(_drawn_rig(tmp_path)))
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    import napari_reflao.correction as correction

    real = correction.calibrate_rig

    def no_better(*args, **kwargs):
        out = real(*args, **kwargs)
        out.improved = False
        return out

    monkeypatch.setattr(correction, "calibrate_rig", no_better)
    w.calibrate_rig(**QUICK)
    wait_idle(w, 600_000)
    assert not errors
    assert w.rig_written is None and not w.profile_path().exists()
    text = w.rig_status.text()
    assert "nothing was written" in text and "no better than the start" in text, text


def test_a_cancelled_rig_calibration_leaves_the_slm_as_it_was(
        sim_core, qtbot, wait_idle, errors, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    before = np.zeros(len(w.rig.exc_rad))
    before[6] = -0.4
    w.rig.display(before, None)
    seen: list[str] = []

    def cancel_at_the_third(line):
        seen.append(str(line))
        if str(line).startswith("pattern 3/"):
            w.runner.cancel()

    w.runner._relay.progress.connect(cancel_at_the_third)
    w.calibrate_rig(**QUICK)
    wait_idle(w, 600_000)
    assert not errors
    assert "cancelled" in w.rig_status.text() and "shows what it showed before" in \
        w.rig_status.text()
    np.testing.assert_allclose(w.rig.exc_rad, before)
    assert w.rig_result is None and not w.profile_path().exists()
    assert w.progress.native.format() == "" and w.progress.value == 0  # idle: blank
