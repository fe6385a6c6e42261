from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from napari_reflao._widgets import CorrectionWidget, aberrated_focus_stack
from napari_reflao._widgets._correction import FOCUS_LAYERS, PREDICTION_LAYERS, SNAP
from napari_reflao.slm import save_coefficients


@pytest.fixture
def aberrated(sim_core):
    sim_core.setProperty("Bench", "AberrationScale", 0.15)
    sim_core.setProperty("Bench", "AberrationSeed", 4)
    return sim_core


def test_predict_apply_revert(viewer, aberrated, tiny_models, qtbot, wait_idle, errors):
    w = CorrectionWidget(viewer, mmcore=aberrated)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    start_exc = np.zeros(28)
    start_exc[4] = 0.3
    w.rig.display(start_exc, None)
    assert w.source.value == SNAP  # a fresh snap by default
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    est = w.estimate
    assert est.exc_rad.shape == (28,) and est.det_rad.shape == (28,)
    for name in (*PREDICTION_LAYERS, FOCUS_LAYERS[0], "focus stack: at focus"):
        assert name in viewer.layers
    assert w.before is not None and 0 < w.before.two_photon < 1
    assert w.metrics.item(0, 0).text() != "n/a"
    w.apply_button.clicked.emit(True)
    wait_idle(w)
    # the negated excitation prediction on top of what was displayed
    np.testing.assert_allclose(w.rig.exc_rad[1:], (start_exc - est.exc_rad)[1:], atol=1e-6)
    np.testing.assert_allclose(w.rig.det_rad, 0)
    assert FOCUS_LAYERS[1] in viewer.layers and w.after is not None
    w.revert_button.clicked.emit(True)
    wait_idle(w)
    np.testing.assert_allclose(w.rig.exc_rad, start_exc)
    assert not errors


def test_closed_loop_runs_and_reports_the_residuals(aberrated, tiny_models, qtbot, wait_idle,
                                                     errors):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.max_iterations.value = 2
    w.params.gain.value = 0.5
    w.loop_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    assert 1 <= len(w.loop_result.residual_rms_rad) <= 3
    assert "closed loop" in w.status.text()
    np.testing.assert_allclose(w.rig.exc_rad[1:], w.loop_result.correction_rad[1:])


def test_a_closed_loop_can_watch_the_two_photon_signal(aberrated, tiny_models, qtbot, wait_idle,
                                                       errors):
    aberrated.setProperty("Bench", "Reflector", "Beads on mirror")  # what fluoresces
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.max_iterations.value = 2
    w.params.watch_signal.value = True
    w.loop_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    loop = w.loop_result
    h = loop.signal_history
    assert len(h) == loop.iterations + 1 and h == sorted(h)
    assert loop.signal_measurements >= 2 and "two-photon signal" in w.status.text()
    # the frames table counts the signal's frames
    assert w.metrics.item(4, 1).text() == str(loop.signal_measurements)


def test_guide_star_mode_uses_the_detection_network(aberrated, tiny_models, qtbot, wait_idle,
                                                    errors):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network3"])
    w.params.mode.value = "guide_star"
    w.predict()
    wait_idle(w)
    assert not errors and w.estimate.det_rad is not None
    # a detection-only network cannot run in mirror mode: said so, with the remedy
    w.params.mode.value = "mirror"
    w.predict()
    wait_idle(w)
    assert errors and "guide_star" in errors[-1]


def test_a_missing_model_is_reported_with_the_cause(sim_core, qtbot, wait_idle, errors,
                                                    tmp_path):
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.model.value = str(tmp_path / "nothing-here")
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
    assert w.params.model.value == "network2"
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
    w.params.model.value = str(tiny_models["network2"])
    assert w.params.method.value == "auto"
    w.correct_button.clicked.emit(True)
    wait_idle(w, timeout_ms=180_000)  # the default search fits the bead images (seconds)
    assert not errors
    res = w.correction_result
    assert res.search_modes == (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    assert res.search_name == "curvature+diversity"
    assert "hybrid" in w.status.text() and "two-photon frames" in w.status.text()
    # the table counts every frame of the correction, and its time on a rig
    assert int(w.metrics.item(3, 1).text()) == res.counts.camera_frames == 6
    assert int(w.metrics.item(4, 1).text()) == res.counts.two_photon_frames > 10
    assert float(w.metrics.item(5, 1).text()) == pytest.approx(res.rig_time_s, abs=0.01)
    assert res.counts.frames <= 45
    # an untrained network cannot help, the guard keeps the focus at least as it was
    assert w.after.two_photon >= w.before.two_photon - 0.01


def test_correct_on_guide_stars_runs_the_watched_loop_then_the_search(
    aberrated, tiny_models, qtbot, wait_idle, errors
):
    aberrated.setProperty("Bench", "Reflector", "Beads in agarose")  # guide stars fluoresce
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network3"])
    w.params.mode.value = "guide_star"
    w.params.max_iterations.value = 1
    w.correct_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    res = w.correction_result
    assert res.loop is not None and res.loop.iterations <= 1
    assert res.search_modes == tuple(range(4, 22))
    assert "watched loop" in w.status.text() and "Z4-Z21" in w.status.text()
    assert w.bars.axes.get_title() == "excitation correction displayed"  # what the SLM shows
    assert int(w.metrics.item(3, 1).text()) == res.counts.camera_frames
    assert int(w.metrics.item(4, 1).text()) == res.counts.two_photon_frames > 20
    # an untrained network cannot help; the loop and the search keep only what raised the signal
    assert w.after.two_photon >= w.before.two_photon - 0.01


def test_the_network_alone_in_mirror_mode_names_the_modes_it_left(
    aberrated, tiny_models, qtbot, wait_idle, errors
):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.params.method.value = "network"
    w.correct()
    wait_idle(w)
    assert not errors
    assert "left alone (a reflected stack cannot see them): Z2 Z3 Z7 Z8 Z9 Z10" in w.status.text()
    odd = [1, 2, 6, 7, 8, 9, 15, 16, 17, 18, 19, 20]
    np.testing.assert_array_equal(w.rig.exc_rad[odd], 0.0)  # from a flat SLM: untouched
    assert w.metrics.item(3, 1).text() == "3" and w.metrics.item(4, 1).text() == "0"


def _predict_directly(model, stack):
    """What the network says of one stack, without the widget (piston 0)."""
    from napari_reflao.network import load_model, predict

    net, spec = load_model(model)
    pred = predict(net, spec, stack)
    exc = np.asarray(pred["exc"], float)[0]
    exc[0] = 0.0
    return exc


def test_a_focus_stack_layer_is_predicted_without_a_microscope(viewer, core, tiny_models, qtbot,
                                                                wait_idle, errors):
    # the sample data: one (3, M, M) layer; no config loaded, so no snap is possible
    data, kwargs, _ = aberrated_focus_stack()[0]
    layer = viewer.add_image(data, **kwargs)
    viewer.add_image(np.zeros((64, 64), np.uint8), name="not a stack")
    w = CorrectionWidget(viewer, mmcore=core)
    viewer.window.add_dock_widget(w)
    assert list(w.source.choices) == [SNAP, layer]  # the layer picker: stacks only
    assert not w.predict_button.enabled  # a fresh snap needs a microscope
    w.params.model.value = str(tiny_models["network2"])
    w.source.value = layer
    assert w.predict_button.enabled
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    np.testing.assert_allclose(w.estimate.exc_rad, _predict_directly(tiny_models["network2"], data),
                               atol=1e-5)
    # the phase maps beside the stack they came from, right of it and top-aligned
    for name in PREDICTION_LAYERS:
        phase = viewer.layers[name]
        assert phase.translate[-1] > layer.extent.world[1][-1]
        assert phase.translate[-2] == layer.translate[-2]
    assert "from aberrated stack" in w.status.text()
    assert w.metrics.item(3, 1).text() == "0"  # no frame taken
    assert "focus stack: at focus" not in viewer.layers  # nothing was snapped


def test_a_dataset_frame_is_predicted_at_the_slider(viewer, core, tiny_stores, tiny_models, qtbot,
                                                     wait_idle, errors):
    from napari_reflao.datasets import open_store

    images, _ = open_store(tiny_stores["coupled"]).read(0, 4)  # (N, 3, M, M)
    layer = viewer.add_image(images, name="dataset")
    viewer.dims.set_current_step(0, 2)  # the third sample
    w = CorrectionWidget(viewer, mmcore=core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.source.value = layer
    w.predict()
    wait_idle(w)
    assert not errors
    np.testing.assert_allclose(w.estimate.exc_rad,
                               _predict_directly(tiny_models["network2"], images[2]), atol=1e-5)
    # the layer list changes: so do the choices
    viewer.layers.remove(layer)
    assert list(w.source.choices) == [SNAP]


def test_the_uncertainty_shows_beside_the_coefficients(viewer, aberrated, tiny_models, qtbot,
                                                        wait_idle, errors, tmp_path,
                                                        monkeypatch):
    from napari_reflao.correction import Corrector

    exc, det = np.zeros(28), np.zeros(28)
    exc[3], det[6] = 0.4, -0.2
    sigma = np.full(28, 0.05)
    sigma[0] = 0.0
    fake = SimpleNamespace(exc_rad=exc, det_rad=det, exc_sigma_rad=sigma,
                           det_sigma_rad=2 * sigma, per_stack={})
    monkeypatch.setattr(Corrector, "estimate", lambda self, stacks: fake)
    w = CorrectionWidget(viewer, mmcore=aberrated)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.predict()
    wait_idle(w)
    assert not errors
    assert w.bars.errors_shown == ["excitation", "detection"]
    assert "standard deviation" in w.status.text()
    # saved with it, loaded back (the file widget's path)
    w.params.file.value = tmp_path / "prediction.json"
    w.save_button.clicked.emit(True)
    saved = json.loads((tmp_path / "prediction.json").read_text())
    assert saved["content"] == "prediction" and saved["det_sigma_rad"][1] == pytest.approx(0.1)
    w.load_button.clicked.emit(True)
    assert not errors
    np.testing.assert_allclose(w.estimate.exc_rad, exc)
    # an estimate without one (today's networks): plain bars
    w.show_estimate(SimpleNamespace(exc_rad=exc, det_rad=det))
    assert w.bars.errors_shown == []


def test_a_correction_file_loads_as_its_negated_prediction(aberrated, qtbot, tmp_path, wait_idle,
                                                           errors):
    exc = np.zeros(28)
    exc[5] = 0.7
    p = save_coefficients(tmp_path / "slm.json", exc, np.zeros(28))  # the SLM widget's file
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.file.value = p
    w.load_button.clicked.emit(True)
    assert not errors
    np.testing.assert_allclose(w.estimate.exc_rad, -exc)
    w.apply_button.clicked.emit(True)  # Apply displays the correction of the file
    wait_idle(w)
    np.testing.assert_allclose(w.rig.exc_rad[:28], exc)
    # nothing to save or load without a file: said so
    w.params.set("file", "")
    w.save_button.clicked.emit(True)
    assert errors and "choose a file" in errors[-1]


def test_the_widget_is_narrow(viewer, aberrated, tiny_models, qtbot, wait_idle, errors):
    # issue 16: at ~500 px minimum the dock squeezed the canvas
    w = CorrectionWidget(viewer, mmcore=aberrated)
    dock = viewer.window.add_dock_widget(w)
    viewer.window._qt_window.show()
    assert w.minimumSizeHint().width() <= 340  # docs/gui.md: 330 px measured
    w.params.model.value = str(tiny_models["network2"])
    w.predict()
    wait_idle(w)
    w.status.setText(w.status.text() + " " + "x" * 300)  # long lines wrap
    qtbot.wait(50)
    assert not errors
    assert w.minimumSizeHint().width() <= 340  # docs/gui.md: 330 px measured
    assert dock.minimumSizeHint().width() <= 400


class _FlatScope:
    """What a Corrector needs of a microscope: an SLM record and a stack."""

    exc_rad = det_rad = np.zeros(8)

    def display(self, exc, det):
        self.exc_rad, self.det_rad = np.asarray(exc, float), np.asarray(det, float)

    def snap_stack(self):
        stack = np.full((3, 16, 16), 2, np.uint8)
        stack[:, 8, 8] = 200  # a reflected focus
        return stack


def test_the_status_names_the_modes_the_uncertainty_gate_kept_off():
    from napari_reflao._widgets._notes import uncertain_note
    from napari_reflao.correction import Corrector

    exc = np.array([0, 0.5, -0.4, 0.3, 0.05, -0.02, 0.6, 0.1])
    sigma = np.array([0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2])  # Z5, Z6, Z8: sigma > |estimate|

    def predictor(stacks):
        k = len(stacks)
        return {"exc": np.tile(exc, (k, 1)), "det": np.tile(exc, (k, 1)),
                "exc_sigma": np.tile(sigma, (k, 1)), "det_sigma": np.tile(sigma, (k, 1))}

    corr = Corrector(_FlatScope(), predictor, n_modes=8)
    assert uncertain_note(corr) == ""  # nothing applied yet
    corr.correct()
    assert uncertain_note(corr) == "; uncertain, left alone: Z5 Z6 Z8"
    assert uncertain_note(corr, among=(2, 3, 4, 5, 6)) == "; uncertain, left alone: Z5 Z6"
    off = Corrector(_FlatScope(), predictor, n_modes=8, uncertainty_threshold=None)
    off.correct()
    assert uncertain_note(off) == ""


def test_the_uncertainty_gate_field_sets_the_corrector_and_zero_turns_it_off(
    aberrated, tiny_models, qtbot
):
    w = CorrectionWidget(mmcore=aberrated)
    qtbot.addWidget(w)
    w.params.model.value = str(tiny_models["network2"])
    assert w.params.uncertainty_threshold.value == 1.0  # Corrector's default
    corr = w._corrector_for(w.params.values())
    assert corr.uncertainty_threshold == 1.0
    w.params.uncertainty_threshold.value = 2.5
    assert w._corrector_for(w.params.values()) is corr  # the same corrector, its undo kept
    assert corr.uncertainty_threshold == 2.5
    w.params.uncertainty_threshold.value = 0.0
    w._corrector_for(w.params.values())
    assert corr.uncertainty_threshold is None  # 0: off, as --uncertainty-threshold 0


def test_a_prediction_far_beyond_the_training_data_is_warned_about(viewer, core, tiny_models,
                                                                   qtbot, wait_idle, errors,
                                                                   monkeypatch):
    """Guide-star mode once predicted 23 rad RMS without a word (issue 27): network2 was
    trained on the recipe at scale 0.25, 1.50 rad RMS per path."""
    from napari_reflao._widgets._notes import plausibility_note, trained_rms
    from napari_reflao.correction import Corrector, Estimate
    from napari_reflao.network import load_model, resolve_model_path

    _, spec = load_model(resolve_model_path("network2"))
    top, what = trained_rms(spec)
    assert abs(top - 1.495) < 0.01 and "scale 0.25" in what
    calm, wild = np.zeros(28), np.zeros(28)
    calm[4], wild[4] = 1.0, 23.0
    assert plausibility_note(Estimate(calm, calm), spec) == ""
    assert "23 rad" in plausibility_note(Estimate(calm, wild), spec)  # either path counts
    _, ranged = load_model(resolve_model_path("network2-range"))
    assert trained_rms(ranged)[0] == 2.5  # the upper bound of its draw of strengths

    data, kwargs, _ = aberrated_focus_stack()[0]
    layer = viewer.add_image(data, **kwargs)
    w = CorrectionWidget(viewer, mmcore=core)
    w.params.model.value = str(tiny_models["network2"])
    w.source.value = layer
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert "Warning" not in w.status.text() or "trained on" not in w.status.text()
    monkeypatch.setattr(Corrector, "estimate", lambda self, stack: Estimate(wild, calm))
    w.predict_button.clicked.emit(True)
    wait_idle(w)
    assert not errors
    text = w.status.text()
    assert "<b>Warning</b>" in text and "23 rad" in text and "trained on" in text, text
    assert "before <b>Apply</b>" in text


def test_the_refinement_models_the_rig_profile_beside_the_config(sim_core, qtbot, tmp_path,
                                                                  monkeypatch):
    # a shipped config: `calibrate rig` (CLI or Calibration widget) writes out/calibration/
    from napari_reflao.optics import RigProfile, draw_rig

    monkeypatch.chdir(tmp_path)
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    form = {"model": "network2", "mode": "mirror", "mapping": "point",
            "uncertainty_threshold": None, "refine": True}
    assert getattr(w._corrector_for(form), "rig", None) is None  # no profile: the typical rig
    profile = draw_rig(5)
    (tmp_path / "out" / "calibration").mkdir(parents=True)
    profile.save(tmp_path / "out" / "calibration" / "reflao_sim.rig.json")
    corr = w._corrector_for(form)  # a new calibration: a new corrector
    loaded = RigProfile.load(tmp_path / "out" / "calibration" / "reflao_sim.rig.json")
    # the rig as its patterns see it: its excitation aberration cancelled beneath every pattern
    assert corr.rig == loaded.as_corrected()
    assert corr.refiner.model.imperfections == profile.as_corrected().imperfections
    np.testing.assert_allclose(
        corr.microscope.system_exc_rad[: profile.system_correction_rad.size],
        profile.system_correction_rad, atol=1e-12)
    assert np.any(profile.system_correction_rad)
    assert w._corrector_for(form, still=True).rig is None  # stacks from layers: no rig


def test_the_ground_truth_counts_the_system_correction_shown_beneath(sim_core, qtbot):
    """On the simulated rig the widget's Strehl / two-photon figures are of what the SLM shows:
    the pattern plus the rig's system correction beneath it."""
    from napari_reflao.truth import BenchTruth

    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    scope = w.rig.microscope
    system = np.zeros(28)
    system[5:9] = [0.4, -0.3, 0.2, 0.3]
    exc = np.zeros(28)
    exc[4] = 0.2
    truth = BenchTruth(w.rig.bench, 28)
    assert w._focus(exc).two_photon == pytest.approx(truth(exc).two_photon)
    scope.set_system_correction(system)
    assert w._focus(exc).two_photon == pytest.approx(truth(exc + system).two_photon)
    assert w._focus(exc).two_photon < truth(exc).two_photon
