"""The Calibration widget measures the excitation's own aberration with the rig (issue 26).

With beads on the calibration mirror and a two-photon detector, Calibrate rig also searches the
excitation beam's static aberration on the two-photon signal; the table shows it, the status
says what it bought, the profile beside the config holds it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from napari_reflao._widgets import CalibrationWidget
from napari_reflao.optics import OpticalParams, RigProfile

J = 15
QUICK = {"modes": (4, 5, 6, 7), "n_modes": J, "fit": ["return_static_rad[Z5]"], "n_heldout": 4}
MODES = tuple(range(5, 16))


def test_calibrate_rig_measures_and_shows_the_excitation_aberration(
        sim_core, qtbot, wait_idle, errors, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    gen = np.random.default_rng(7301)
    c = gen.normal(size=len(MODES))
    c *= 0.5 / np.sqrt(np.sum(c**2))
    truth = RigProfile.typical().with_values(
        {"return_static_rad[Z5]": 0.25,
         **{f"exc_static_rad[Z{j}]": float(v) for j, v in zip(MODES, c, strict=True)}})
    path = replace(truth, params=OpticalParams()).save(tmp_path / "truth.rig.json")
    sim_core.setProperty("Bench", "RigProfile", str(path))
    sim_core.setProperty("Bench", "Reflector", "Beads on mirror")
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.calibrate_rig(**QUICK)
    wait_idle(w, 600_000)
    assert not errors
    out = w.rig_result
    assert out is not None and out.improved and out.excitation is not None
    names = [w.rig_table.item(i, 0).text() for i in range(w.rig_table.rowCount())]
    assert [f"exc_static_rad[Z{j}]" for j in MODES] == names[-len(MODES):]
    text = w.rig_status.text()
    assert "excitation's own aberration" in text and "two-photon" in text, text
    assert "pupil's frame" in text and "replayed 8 times" in text, text
    assert "two-photon frames" in w.rig_status.toolTip()
    # and the two-photon curvature at the optimum, Z4..Z28 (the microscope shows 28 modes)
    assert "two-photon curvature of 25 modes measured (51 frames" in text, text
    written = RigProfile.load(w.rig_written)
    assert sorted(written.two_photon_curvature) == list(range(4, 29))
    measured = np.asarray(written.imperfections.exc_static_rad)[4:15]
    assert np.sqrt(np.sum((measured - c) ** 2)) < 0.1  # the truth, to a tenth of a radian
    assert not w.rig.microscope.system_exc_rad.any()  # restored: Correct shows it, not this


def test_without_beads_the_status_says_it_was_not_measured(
        sim_core, qtbot, wait_idle, errors, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    truth = RigProfile.typical().with_values({"return_static_rad[Z5]": 0.25})
    path = replace(truth, params=OpticalParams()).save(tmp_path / "truth.rig.json")
    sim_core.setProperty("Bench", "RigProfile", str(path))
    sim_core.setProperty("Bench", "Reflector", "Mirror")
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.calibrate_rig(**QUICK)
    wait_idle(w, 600_000)
    assert not errors
    assert w.rig_result is not None and w.rig_result.excitation is None
    assert "was not measured" in w.rig_status.text() and "dark" in w.rig_status.text()
