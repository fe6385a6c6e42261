"""What the widgets say is what is true (issue 27 items 2, 3, 5, 7, 8, 9, 12): an idle progress
bar is blank, "saturated" is bold only when pixels are, the predicted RMS is filled after a
Closed loop, Apply is not promised where it cannot run, the simulated ground truth failing is no
failed action, the expected errors of a sitting (a missing config, a store that exists) leave no
traceback on the terminal, a refused Dataset or Training run speaks of the widget's own
controls, and a cancel acts within seconds."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from qtpy.QtWidgets import QProgressBar

from napari_reflao._widgets import (
    CorrectionWidget,
    DatasetWidget,
    FocusStackWidget,
    MicroscopeWidget,
    aberrated_focus_stack,
)


def progress_texts(widget) -> list[str]:
    """What each of the widget's progress bars reads."""
    return [bar.text() for bar in widget.findChildren(QProgressBar)]


@pytest.mark.parametrize("loaded", [False, True], ids=["no config", "simulated rig"])
def test_an_idle_progress_bar_reads_nothing_not_0_percent(core, sim_cfg, qtbot, widget_classes,
                                                          loaded):
    if loaded:
        from napari_reflao.rig import rig_for

        rig_for(core).load_config(sim_cfg)
    widgets = [cls(mmcore=core) for cls in widget_classes]
    for w in widgets:
        qtbot.addWidget(w)
    texts = {type(w).__name__: progress_texts(w) for w in widgets}
    # the Dataset, Training, Correction and Calibration widgets have bars
    assert sum(len(t) for t in texts.values()) >= 5, texts
    assert all(t == "" for ts in texts.values() for t in ts), texts


def test_the_snap_status_is_bold_only_when_pixels_saturate(sim_core, qtbot, wait_idle, errors,
                                                           monkeypatch):
    w = FocusStackWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    stack = np.full((3, 192, 192), 20, np.uint8)
    stack[1, 90:94, 90:94] = 254  # bright, not saturated
    monkeypatch.setattr(w.rig, "snap_stack", lambda: stack.copy())  # what the cameras read
    w.snap()
    wait_idle(w)
    assert "peak 254 counts" in w.status.text()
    assert "<b>" not in w.status.text() and "saturated" not in w.status.text()
    stack[1, 91, 91] = 255  # one pixel of 110 592: a count, not "0.00 %"
    w.snap()
    wait_idle(w)
    assert not errors
    assert w.status.text().endswith("peak 255 counts, <b>1 pixel saturated (0.0009 %)</b>")


def test_the_predicted_rms_is_shown_after_a_closed_loop(sim_core, tiny_models, qtbot, wait_idle,
                                                        errors):
    from napari_reflao._widgets._correction import METRIC_ROWS

    sim_core.setProperty("Bench", "AberrationScale", 0.15)
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.max_iterations.value = 2
    w.loop_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    row = METRIC_ROWS.index("predicted RMS (rad)")
    last = w.loop_result.residual_rms_rad[-1]  # the network's last reading of what is left
    assert w.metrics.item(row, 1).text() == f"{last:.3f}"
    first = w.loop_result.residual_rms_rad[0]  # and its first, of the stack before the loop
    assert w.metrics.item(row, 0).text() == f"{first:.3f}"
    assert w.progress.native.text().endswith("updates")  # Closed loop has its progress bar


def test_apply_is_not_promised_without_a_microscope(viewer, core, tiny_models, qtbot, wait_idle,
                                                    errors):
    data, kwargs, _ = aberrated_focus_stack()[0]
    layer = viewer.add_image(data, **kwargs)
    w = CorrectionWidget(viewer, mmcore=core)  # no config loaded: nothing to apply it to
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.source.value = layer
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors and w.estimate is not None
    text = w.status.text()
    assert not w.apply_button.enabled
    assert "displays the correction" not in text and "Load a config" in text, text


def test_a_ground_truth_the_bench_cannot_compute_is_na_not_a_failed_apply(
        sim_core, tiny_models, qtbot, wait_idle, errors, monkeypatch):
    from napari_reflao.optics import PhaseStepError
    from napari_reflao.truth import BenchTruth

    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.uncertainty_threshold.value = 0.0  # every mode: the whole prediction is applied
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors

    def too_steep(*_a, **_kw):
        raise PhaseStepError("phase step of 4 rad between pupil pixels; increase pupil_size_px "
                             "above 128")

    monkeypatch.setattr(BenchTruth, "__call__", too_steep)  # a view of the simulation only
    w.apply_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    assert w.rig.history == ("Apply",)  # applied: one step, what the SLM shows
    np.testing.assert_allclose(w.rig.exc_rad[1:], -w.estimate.exc_rad[1:], atol=1e-6)
    assert w.metrics.item(0, 1).text() == "n/a" and "correction applied" in w.status.text()
    assert "pupil_size_px" not in w.status.text()  # a setting the GUI does not have


def test_the_expected_errors_of_a_sitting_leave_no_traceback(core, qtbot, tmp_path, wait_idle,
                                                             errors, caplog):
    scope = MicroscopeWidget(mmcore=core)
    data = DatasetWidget(mmcore=core)
    qtbot.addWidget(scope)
    qtbot.addWidget(data)
    data.params.backend.value = "direct"
    data.params.n_samples.value = 2
    data.params.chunk_size.value = 2
    data.params.path.value = tmp_path / "d.zarr"
    data.generate()
    wait_idle(data)
    assert not errors
    with caplog.at_level(logging.INFO):
        scope.load(tmp_path / "no-such.cfg")  # a missing config
        wait_idle(scope)
        data.generate()  # the store exists
        wait_idle(data)
    assert len(errors) == 2, errors
    assert "no-such.cfg" in errors[0] and "exists" in errors[1]
    assert not any(r.exc_info for r in caplog.records), [r.getMessage() for r in caplog.records]
    assert "report it" not in " ".join(errors)


def test_a_cancelled_measurement_stops_within_seconds(sim_core, tiny_models, qtbot, wait_idle,
                                                      errors, monkeypatch):
    from napari_reflao._widgets import CalibrationWidget

    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.matrix_form.model.value = str(tiny_models["network3"])
    w.matrix_form.n_modulations.value = 200  # about a minute of work on this machine
    scope = w.rig.microscope
    snap, count, pressed = scope.snap_stack, iter(range(1, 10**6)), []

    def snap_and_cancel() -> np.ndarray:
        if next(count) == 3:
            w.runner.cancel()  # what the Cancel button calls
            pressed.append(time.perf_counter())
        return snap()

    monkeypatch.setattr(scope, "snap_stack", snap_and_cancel)
    w.measure()
    qtbot.waitUntil(lambda: not w.runner.is_busy, timeout=60_000)
    took_s = time.perf_counter() - pressed[0]
    assert took_s < 3.0, f"the cancel took {took_s:.1f} s to act"  # it once took 20 s
    assert not errors and "cancelled" in w.matrix_status.text()


def test_a_refused_dataset_or_training_run_says_so_in_the_widgets_words(
        core, tiny_stores, qtbot, tmp_path, wait_idle, errors):
    from napari_reflao._widgets import TrainingWidget
    from napari_reflao.training import CHECKPOINT_FILE

    data = DatasetWidget(mmcore=core)
    qtbot.addWidget(data)
    data.params.backend.value = "direct"
    data.params.n_samples.value = 4
    data.params.chunk_size.value = 2
    data.params.path.value = tmp_path / "d.zarr"
    data.generate()
    wait_idle(data)
    data.generate()  # the store exists, overwrite not ticked
    wait_idle(data)
    assert len(errors) == 1 and "press Resume" in errors[0]
    assert "not generated" in data.status.text()
    assert data.progress.native.text() == ""  # idle again, not "0 / 4 samples"

    train = TrainingWidget(mmcore=core)
    qtbot.addWidget(train)
    run = tmp_path / "run"
    run.mkdir()
    (run / CHECKPOINT_FILE).write_bytes(b"")  # a run was started there
    train.params.dataset.value = tiny_stores["coupled"]
    train.params.out.value = run
    train.train()  # not Resume
    wait_idle(train)
    assert len(errors) == 2
    assert "already holds a training run: press Resume" in errors[1], errors[1]
    assert "resume=True" not in errors[1] and "--resume" not in errors[1]
    text = train.status.text()
    assert "not trained" in text and "training network2" not in text, text
    assert progress_texts(train) == ["", ""]  # not "epoch 0 / 1", "step 0 / 1"


def test_a_prediction_from_a_small_stack_layer_fails_and_says_so(viewer, core, tiny_models,
                                                                 qtbot, wait_idle, errors):
    stack = np.random.default_rng(0).integers(5, 200, (3, 64, 64)).astype(np.uint8)
    layer = viewer.add_image(stack, name="small stack")
    w = CorrectionWidget(viewer, mmcore=core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.source.value = layer  # a focus stack, not of the network's 192 x 192
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert len(errors) == 1 and w.estimate is None
    text = w.status.text()
    assert "Prediction failed" in text and "predicting" not in text, text
    assert "192, 192" in errors[0]  # the shape the network reads


def test_the_hybrid_on_a_rig_without_a_detector_fails_and_says_so(core, sim_cfg, tiny_models,
                                                                  qtbot, wait_idle, errors,
                                                                  tmp_path):
    from napari_reflao.rig import rig_for

    cfg = tmp_path / "no_detector.cfg"  # the simulated rig without its two-photon detector
    cfg.write_text("".join(line for line in sim_cfg.read_text().splitlines(keepends=True)
                           if "TwoPhoton" not in line))
    rig_for(core).load_config(cfg)
    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.method.value = "hybrid"
    frame = np.array(core.getSLMImage(core.getSLMDevice()), copy=True)
    w.correct_button.clicked.emit(True)
    wait_idle(w)
    assert len(errors) == 1
    text = w.status.text()
    assert "Correction failed" in text and "correcting" not in text, text
    assert w.rig.history == ()  # the failed action is no step
    np.testing.assert_array_equal(core.getSLMImage(core.getSLMDevice()), frame)


def test_first_correct_in_guide_star_mode_on_the_default_sample_works(sim_core, tiny_models,
                                                                      qtbot, wait_idle, errors):
    # the default sample is a mirror: no fluorescence, a dark two-photon frame
    assert sim_core.getProperty("Bench", "Reflector") == "Mirror"
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.mode.value = "guide_star"
    w.params.model.value = str(tiny_models["network3"])
    w.params.max_iterations.value = 1
    assert w.params.method.value == "auto"
    w.correct_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    text = w.status.text()
    assert "two-photon frame is dark" in text and "network alone" in text, text
    assert w.rig.history == ("Correct (auto)",)


def test_a_correspondence_matrix_comes_back_with_its_config_after_a_restart(sim_cfg, qtbot,
                                                                           errors):
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_reflao._widgets import CalibrationWidget
    from napari_reflao.rig import rig_for

    matrix = np.diag([(-1.0) ** (j % 2) for j in range(28)])  # any matrix; +/-1 on the diagonal
    first = UniMMCore()
    w = CalibrationWidget(mmcore=first)
    qtbot.addWidget(w)
    w.rig.load_config(sim_cfg)
    w.set_matrix(matrix)  # what Measure or Load leave: saved with the config's calibration
    w.close()
    first.unloadAllDevices()

    again = UniMMCore()  # napari started anew
    w2 = CalibrationWidget(mmcore=again)
    qtbot.addWidget(w2)
    rig_for(again).load_config(sim_cfg)
    qtbot.waitUntil(lambda: w2.matrix is not None)
    np.testing.assert_array_equal(w2.matrix, matrix)
    assert w2.rig.correspondence is w2.matrix  # the Correction widget's, without a Load
    assert "restored" in w2.matrix_status.text(), w2.matrix_status.text()
    assert not errors
    again.unloadAllDevices()


def test_the_focus_stack_layers_are_refreshed_after_correct(viewer, sim_core, tiny_models,
                                                            qtbot, wait_idle, errors):
    sim_core.setProperty("Bench", "AberrationScale", 0.15)
    stack = FocusStackWidget(viewer, mmcore=sim_core)
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(stack)
    viewer.window.add_dock_widget(w)
    stack.snap()
    wait_idle(stack)
    layer = viewer.layers["focus stack: at focus"]
    snapped = np.array(layer.data, copy=True)
    w.params.model.value = str(tiny_models["network2"])
    w.params.method.value = "network"
    w.correct_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    assert viewer.layers["focus stack: at focus"] is layer  # updated in place
    assert not np.array_equal(layer.data, snapped)  # the cameras with the correction on


def test_correct_shows_its_result_over_several_event_loop_turns(viewer, sim_core, tiny_models,
                                                                qtbot, wait_idle, errors):
    from qtpy.QtCore import QTimer

    sim_core.setProperty("Bench", "Reflector", "Beads on mirror")  # two-photon frames too
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.method.value = "network"
    turns = [0]  # a zero-interval timer fires once per pass of the event loop
    ticker = QTimer()
    ticker.setInterval(0)
    ticker.timeout.connect(lambda: turns.__setitem__(0, turns[0] + 1))
    inserted: list[tuple[str, int]] = []
    viewer.layers.events.inserted.connect(lambda e: inserted.append((e.value.name, turns[0])))
    ticker.start()
    w.correct_button.clicked.emit(True)
    at_click = turns[0]
    wait_idle(w, 120_000)
    ticker.stop()
    assert not errors
    counts = [t for _, t in inserted]
    assert len(counts) >= 6, inserted  # focus stack, two-photon frames, focus before / after
    assert counts[0] > at_click + 10  # the loop turned while the correction ran (the worker)
    assert len(set(counts)) >= 4, inserted  # never the whole result in one pass
