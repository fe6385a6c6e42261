from __future__ import annotations

import numpy as np
import pytest

from napari_reflao._widgets import CorrectionWidget
from napari_reflao._widgets._correction import FOCUS_LAYERS, PREDICTION_LAYERS


@pytest.fixture
def aberrated(sim_core):
    sim_core.setProperty("Bench", "AberrationScale", 0.15)
    sim_core.setProperty("Bench", "AberrationSeed", 4)
    return sim_core


def test_predict_apply_revert(viewer, aberrated, tiny_models, qtbot, wait_idle, errors):
    w = CorrectionWidget(viewer, mmcore=aberrated)
    viewer.window.add_dock_widget(w)
    w.model.setText(str(tiny_models["network2"]))
    start_exc = np.zeros(28)
    start_exc[4] = 0.3
    w.rig.display(start_exc, None)
    w.predict()
    wait_idle(w)
    assert not errors
    est = w.estimate
    assert est.exc_rad.shape == (28,) and est.det_rad.shape == (28,)
    for name in (*PREDICTION_LAYERS, FOCUS_LAYERS[0], "focus stack: at focus"):
        assert name in viewer.layers
    assert w.before is not None and 0 < w.before.two_photon < 1
    assert w.metrics.item(0, 0).text() != "n/a"
    w.apply()
    wait_idle(w)
    # the negated excitation prediction on top of what was displayed
    np.testing.assert_allclose(w.rig.exc_rad[1:], (start_exc - est.exc_rad)[1:], atol=1e-6)
    np.testing.assert_allclose(w.rig.det_rad, 0)
    assert FOCUS_LAYERS[1] in viewer.layers and w.after is not None
    w.revert()
    wait_idle(w)
    np.testing.assert_allclose(w.rig.exc_rad, start_exc)
    assert not errors


def test_closed_loop_runs_and_reports_the_residuals(aberrated, tiny_models, qtbot, wait_idle,
                                                     errors):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.model.setText(str(tiny_models["network2"]))
    w.iterations.setValue(2)
    w.gain.setValue(0.5)
    w.closed_loop()
    wait_idle(w)
    assert not errors
    assert 1 <= len(w.loop_result.residual_rms_rad) <= 3
    assert "closed loop" in w.status.text()
    np.testing.assert_allclose(w.rig.exc_rad[1:], w.loop_result.correction_rad[1:])


def test_guide_star_mode_uses_the_detection_network(aberrated, tiny_models, qtbot, wait_idle,
                                                    errors):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.model.setText(str(tiny_models["network3"]))
    w.mode.setCurrentIndex(w.mode.findData("guide_star"))
    w.predict()
    wait_idle(w)
    assert not errors and w.estimate.det_rad is not None
    # a detection-only network cannot run in mirror mode: said so, with the remedy
    w.mode.setCurrentIndex(w.mode.findData("mirror"))
    w.predict()
    wait_idle(w)
    assert errors and "guide_star" in errors[-1]


def test_a_missing_model_is_reported_with_the_cause(sim_core, qtbot, wait_idle, errors,
                                                    tmp_path):
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.model.setText(str(tmp_path / "nothing-here"))
    w.predict()
    wait_idle(w)
    assert errors and "Prediction failed" in errors[-1] and "nothing-here" in errors[-1]


def test_the_default_shipped_model_improves_the_focus(viewer, sim_core, qtbot, wait_idle, errors):
    # out of the box: no model chosen, the demo's sample (a layer 0.5 mm above the mirror)
    for prop, value in (("AberrationScale", 0.25), ("AberrationSeed", 0),
                        ("LayerDistance_um", 500.0)):
        sim_core.setProperty("Bench", prop, value)
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    assert w.model.text() == "network2"
    w.predict()
    wait_idle(w)
    w.apply()
    wait_idle(w)
    assert not errors
    assert w.before is not None and w.after is not None
    assert w.before.strehl < 0.2 and w.after.strehl > 2.5 * w.before.strehl
    assert w.after.two_photon > 3 * w.before.two_photon


def test_correct_runs_the_hybrid_on_a_rig_with_a_two_photon_detector(
    aberrated, tiny_models, qtbot, wait_idle, errors
):
    aberrated.setProperty("Bench", "Reflector", "Beads on mirror")  # what fluoresces
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.model.setText(str(tiny_models["network2"]))
    assert w.method.currentData() == "auto"
    w.correct()
    wait_idle(w)
    assert not errors
    res = w.correction_result
    assert res.search_modes == (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    assert "hybrid" in w.status.text() and "two-photon frames" in w.status.text()
    # the table counts every frame of the correction, and its time on a rig
    assert int(w.metrics.item(3, 1).text()) == res.counts.camera_frames == 6
    assert int(w.metrics.item(4, 1).text()) == res.counts.two_photon_frames > 10
    assert float(w.metrics.item(5, 1).text()) == pytest.approx(res.rig_time_s, abs=0.01)
    assert res.counts.frames <= 45
    # an untrained network cannot help, the guard keeps the focus at least as it was
    assert w.after.two_photon >= w.before.two_photon - 0.01


def test_the_network_alone_in_mirror_mode_names_the_modes_it_left(
    aberrated, tiny_models, qtbot, wait_idle, errors
):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.model.setText(str(tiny_models["network2"]))
    w.method.setCurrentIndex(w.method.findData("network"))
    w.correct()
    wait_idle(w)
    assert not errors
    assert "left alone (a reflected stack cannot see them): Z2 Z3 Z7 Z8 Z9 Z10" in w.status.text()
    odd = [1, 2, 6, 7, 8, 9, 15, 16, 17, 18, 19, 20]
    np.testing.assert_array_equal(w.rig.exc_rad[odd], 0.0)  # from a flat SLM: untouched
    assert w.metrics.item(3, 1).text() == "3" and w.metrics.item(4, 1).text() == "0"
