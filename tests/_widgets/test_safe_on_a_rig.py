"""Safe on a real rig (issue 27): every action is one step, a cancel or a failure restores what
the SLM showed (read back from the SLM device), Revert undoes one user action, and nothing on
the screen outlives the state it describes."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from napari_reflao._widgets import CalibrationWidget, CorrectionWidget, SLMWidget
from napari_reflao._widgets._correction import FOCUS_LAYERS, PREDICTION_LAYERS
from napari_reflao.acquisition import CameraError
from napari_reflao.devices import GEOMETRY_PROPERTIES


def displayed(core) -> tuple[np.ndarray, dict[str, str]]:
    """The frame the SLM device shows (both halves), read back, and its pupil geometry."""
    slm = core.getSLMDevice()
    return (np.array(core.getSLMImage(slm), copy=True),
            {p: core.getProperty(slm, p) for p in GEOMETRY_PROPERTIES})


def assert_displays(core, expected: tuple[np.ndarray, dict[str, str]]) -> None:
    frame, geometry = displayed(core)
    assert geometry == expected[1]
    np.testing.assert_array_equal(frame, expected[0])


def a_correction(rig) -> np.ndarray:
    """Display a prior correction on both halves (an SLM-widget Apply); return its exc_rad."""
    exc = np.zeros(28)
    exc[[4, 6, 10]] = (0.4, -0.3, 0.2)
    rig.display(exc, -exc, step="SLM: Apply")
    return exc


def cancel_at_stack(w, n: int, monkeypatch) -> None:
    """Press ``w``'s Cancel while its task snaps its ``n``-th stack (the task is half-way).

    The click lands in the task's thread, before the snap returns: the task stops at its next
    check, whatever the speed of the machine.
    """
    scope = w.rig.microscope
    snap = scope.snap_stack
    count = iter(range(1, 10**6))

    def snap_and_cancel() -> np.ndarray:
        if next(count) == n:
            w.runner.cancel()  # what the Cancel button calls (thread-safe)
        return snap()

    monkeypatch.setattr(scope, "snap_stack", snap_and_cancel)


@pytest.mark.parametrize("half", ["exc", "det"])
def test_a_cancelled_centring_leaves_the_slm_and_the_pupil_as_they_were(
        sim_core, qtbot, wait_idle, errors, monkeypatch, half):
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    exc = a_correction(w.rig)
    before = displayed(sim_core)
    w.centring_form.half.value = half
    w.centring_form.steps.value = 5
    cancel_at_stack(w, 3, monkeypatch)  # the pattern is on, the pupil moved
    w.centre()
    wait_idle(w)
    assert not errors
    assert_displays(sim_core, before)
    np.testing.assert_array_equal(w.rig.exc_rad, exc)
    np.testing.assert_array_equal(w.rig.det_rad, -exc)
    assert "cancelled" in w.centring_status.text()
    assert w.progress.value == 0 and w.progress.native.text() == ""  # idle, not "26%"
    assert w.centre_x.value == float(sim_core.getProperty(
        "SLM", "ExcCentreX_px" if half == "exc" else "DetCentreX_px"))


def test_a_cancelled_measurement_leaves_no_modulation_on_the_slm(sim_core, tiny_models, qtbot,
                                                                 wait_idle, errors, monkeypatch):
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    a_correction(w.rig)
    before = displayed(sim_core)
    w.matrix_form.model.value = str(tiny_models["network3"])
    w.matrix_form.n_modulations.value = 200
    cancel_at_stack(w, 2, monkeypatch)
    w.measure()
    wait_idle(w)
    assert not errors
    assert_displays(sim_core, before)
    assert w.rig.correspondence is None and "cancelled" in w.matrix_status.text()
    assert w.progress.value == 0


def test_a_correction_that_fails_half_way_restores_the_slm(viewer, sim_core, tiny_models, qtbot,
                                                           wait_idle, errors, monkeypatch):
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    sim_core.setProperty("Bench", "Reflector", "Beads on mirror")
    a_correction(w.rig)
    before = displayed(sim_core)

    def fails_after_displaying(corrector, signal, **_kw):
        corrector.microscope.display(np.ones(28), np.ones(28))
        corrector.microscope.core.setProperty("SLM", "ExcCentreX_px", 470.0)
        raise CameraError("CamFocus", "the camera fell off the table")

    monkeypatch.setattr("napari_reflao.correction.hybrid_correct", fails_after_displaying)
    w.correct_button.clicked.emit(True)
    wait_idle(w)
    assert_displays(sim_core, before)
    assert len(errors) == 1 and "CamFocus" in errors[0]
    text = w.status.text()
    assert "Correction failed" in text and "the SLM shows what it showed before" in text
    assert "correcting" not in text
    assert w.progress.value == 0 and w.progress.native.text() == ""
    assert w.rig.history == ("SLM: Apply",)  # the failed action is no step


def test_a_cancelled_closed_loop_restores_the_slm(sim_core, tiny_models, qtbot, wait_idle,
                                                  errors, monkeypatch):
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.max_iterations.value = 20
    w.params.gain.value = 0.2
    w.params.uncertainty_threshold.value = 0.0  # every mode: the update changes the SLM
    a_correction(w.rig)
    before = displayed(sim_core)
    cancel_at_stack(w, 2, monkeypatch)  # one update is on the SLM
    w.loop_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    assert_displays(sim_core, before)
    assert "cancelled" in w.status.text() and "closed loop …" not in w.status.text()


def test_revert_undoes_one_user_action_whatever_it_displayed(sim_core, tiny_models, qtbot,
                                                              wait_idle, errors):
    slm = SLMWidget(mmcore=sim_core)
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(slm)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.uncertainty_threshold.value = 0.0  # every mode: each update changes the SLM
    w.params.max_iterations.value = 3
    w.params.gain.value = 0.5
    flat = displayed(sim_core)
    assert not w.revert_button.enabled  # nothing to undo yet
    slm._spins[(0, 5)].value = 0.5
    slm.apply_button.clicked.emit(True)
    wait_idle(slm)
    after_apply = displayed(sim_core)
    slm.zero_button.clicked.emit(True)
    wait_idle(slm)
    slm._spins[(0, 6)].value = -0.4
    slm.apply_button.clicked.emit(True)
    wait_idle(slm)
    after_edit = displayed(sim_core)
    w.loop_button.clicked.emit(True)  # several updates (and maybe one taken back): one action
    wait_idle(w, 120_000)
    assert not errors
    assert w.rig.history == ("SLM: Apply", "SLM: Zero", "SLM: Apply", "Closed loop")
    assert "Closed loop" in w.revert_button.tooltip
    w.revert_button.clicked.emit(True)
    wait_idle(w)
    assert_displays(sim_core, after_edit)  # the state before the loop, not one inside it
    assert "undone: Closed loop" in w.status.text()
    w.revert_button.clicked.emit(True)
    wait_idle(w)
    w.revert_button.clicked.emit(True)  # the Zero is a step too
    wait_idle(w)
    assert_displays(sim_core, after_apply)
    w.revert_button.clicked.emit(True)
    wait_idle(w)
    assert_displays(sim_core, flat)
    assert not w.revert_button.enabled
    qtbot.waitUntil(lambda: slm.coefficients()[0][4] == 0.0)  # the editor follows every undo


def test_the_slm_layers_show_what_is_displayed_not_unapplied_edits(viewer, sim_core, qtbot,
                                                                    wait_idle):
    slm = SLMWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(slm)
    layer = viewer.layers["SLM: excitation phase"]
    shown = np.array(layer.data, copy=True)
    slm._spins[(0, 4)].value = 1.0  # edited, not applied
    assert "not displayed" in slm.status.text()
    np.testing.assert_array_equal(layer.data, shown)
    slm.apply_button.clicked.emit(True)
    wait_idle(slm)
    qtbot.waitUntil(lambda: not np.array_equal(layer.data, shown, equal_nan=True))
    assert layer.metadata["coefficients_rad"][3] == 1.0


def test_first_correct_with_the_defaults_on_the_default_sample_works(sim_core, tiny_models, qtbot,
                                                                     wait_idle, errors):
    # the default sample is a mirror: no fluorescence, a dark two-photon frame
    assert sim_core.getProperty("Bench", "Reflector") == "Mirror"
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    assert w.params.method.value == "auto"
    w.correct_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    text = w.status.text()
    assert "two-photon frame is dark" in text and "network alone" in text
    assert w.rig.history == ("Correct (auto)",)
    assert w.progress.native.text().endswith("frames")


def test_a_failed_prediction_says_so_instead_of_predicting(viewer, sim_core, qtbot, wait_idle,
                                                           errors):
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = "no-such-model-anywhere"
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert len(errors) == 1
    assert "Prediction failed" in w.status.text() and "predicting" not in w.status.text()


def test_expected_errors_have_no_traceback_a_bug_has_one(sim_core, qtbot, wait_idle, errors,
                                                         caplog, monkeypatch):
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = "no-such-model-anywhere"
    with caplog.at_level(logging.INFO):
        w.predict_button.clicked.emit(True)
        wait_idle(w)
        w.save_button.clicked.emit(True)  # no file chosen
    assert len(errors) == 2 and "choose a file first" in errors[1]
    assert all(r.exc_info is None for r in caplog.records)
    assert "report it" not in " ".join(errors)
    caplog.clear()

    def bug(*_a, **_kw):
        raise KeyError("a bug")

    monkeypatch.setattr(w, "_corrector_for", bug)
    with caplog.at_level(logging.INFO):
        w.predict_button.clicked.emit(True)
        wait_idle(w)
    assert any(r.exc_info is not None for r in caplog.records)  # a bug keeps its traceback
    assert "report it at https://" in errors[-1]


def test_a_new_config_clears_the_old_rigs_results(viewer, sim_core, sim_cfg, tiny_models, qtbot,
                                                  wait_idle, errors):
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors and w.estimate is not None
    assert PREDICTION_LAYERS[0] in viewer.layers and FOCUS_LAYERS[0] in viewer.layers
    assert w.metrics.item(0, 0) is not None
    w.rig.load_config(sim_cfg)
    qtbot.waitUntil(lambda: w.estimate is None)
    assert PREDICTION_LAYERS[0] not in viewer.layers and FOCUS_LAYERS[0] not in viewer.layers
    assert w.metrics.item(0, 0) is None and not w.apply_button.enabled
    assert w.status.text() == ""


def test_a_centring_survives_a_restart_of_the_gui(sim_cfg, qtbot, wait_idle, errors):
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_reflao.rig import rig_for

    first = UniMMCore()
    w = CalibrationWidget(mmcore=first)
    qtbot.addWidget(w)
    w.rig.load_config(sim_cfg)
    w.centre_x.value = 470.5  # typed in: a step, and the config's calibration
    qtbot.waitUntil(lambda: float(first.getProperty("SLM", "ExcCentreX_px")) == 470.5)
    w.close()
    first.unloadAllDevices()

    again = UniMMCore()  # napari started anew: a new core
    w2 = CalibrationWidget(mmcore=again)
    qtbot.addWidget(w2)
    rig_for(again).load_config(sim_cfg)
    qtbot.waitUntil(lambda: "restored" in w2.centring_status.text())
    assert float(again.getProperty("SLM", "ExcCentreX_px")) == 470.5
    assert w2.centre_x.value == 470.5
    assert not errors
    again.unloadAllDevices()


def test_correct_shows_the_two_photon_frames_and_the_stack_after(viewer, sim_core, tiny_models,
                                                                 qtbot, wait_idle, errors):
    from napari_reflao._widgets._correction import TWO_PHOTON_LAYERS

    sim_core.setProperty("Bench", "Reflector", "Beads on mirror")  # what fluoresces
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.method.value = "network"
    w.correct_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    before, after = (viewer.layers[name] for name in TWO_PHOTON_LAYERS)
    assert before.data.shape == after.data.shape == (256, 256) and after.data.max() > 0
    assert tuple(before.contrast_limits) == tuple(after.contrast_limits)  # one scale
    assert "focus stack: at focus" in viewer.layers  # the cameras with the correction on
    assert int(w.metrics.item(4, 1).text()) == 0  # the views are not the correction's frames


def test_a_model_trained_for_the_other_mode_is_not_taken_silently(sim_core, tiny_models, qtbot,
                                                                   wait_idle, errors):
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    from napari_reflao.network.spec import DEFAULT_MODELS

    w.params.mode.value = "guide_star"
    assert w.params.model.value == DEFAULT_MODELS["guide_star"]
    w.rig.model_ready.emit(str(tiny_models["network2"]))  # trained in the Training widget
    qtbot.waitUntil(lambda: "kept the guide-star model" in w.status.text())
    assert w.params.model.value == DEFAULT_MODELS["guide_star"]
    w.rig.model_ready.emit(str(tiny_models["network3"]))
    qtbot.waitUntil(lambda: w.params.model.value == str(tiny_models["network3"]))
    # typed in by hand: used, with a warning in the status line
    w.params.model.value = str(tiny_models["network2"])
    w.predict()
    wait_idle(w)
    assert not errors
    assert "Warning" in w.status.text() and "trained for mirror stacks" in w.status.text()
