from __future__ import annotations

import numpy as np

from napari_reflao._widgets import FocusStackWidget
from napari_reflao._widgets._focus_stack import plane_names


def test_snap_puts_the_three_planes_in_layers_updated_in_place(viewer, sim_core, errors,
                                                               wait_idle):
    w = FocusStackWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.snap()
    wait_idle(w)
    names = plane_names(3)
    assert [n for n in names if n in viewer.layers] == names
    layers = [viewer.layers[n] for n in names]
    first = [layer.data.copy() for layer in layers]
    assert all(d.shape == (192, 192) and d.dtype == np.uint8 and d.max() > 10 for d in first)
    assert max(d.max() for d in first) >= 200  # auto exposure: the peak reads 240
    w.snap()
    wait_idle(w)
    assert [viewer.layers[n] for n in names] == layers  # the same layer objects
    assert any(not np.array_equal(a, layer.data) for a, layer in zip(first, layers, strict=True))
    assert len(viewer.layers) == 3
    assert not errors


def test_live_view_streams_until_stopped(viewer, sim_core, qtbot, wait_idle):
    w = FocusStackWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.interval_ms.value = 0
    w.live_button.value = True  # pressed
    qtbot.waitUntil(lambda: "live:" in w.status.text(), timeout=10_000)
    w.live_button.value = False
    wait_idle(w)
    assert not w.live_button.value


def test_closing_the_viewer_stops_the_live_view(make_viewer, sim_core, qtbot):
    viewer = make_viewer()
    w = FocusStackWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.start_live()
    qtbot.waitUntil(lambda: "live:" in w.status.text(), timeout=10_000)
    task = w.runner._task
    viewer.close()
    assert task.done.wait(10)


def test_exposure_sets_every_camera(sim_core, qtbot):
    w = FocusStackWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.auto_exposure.value = False
    assert sim_core.getProperty("Bench", "ExposureMode") == "Manual"
    w.exposure.value = 3.5
    for cam in ("CamBefore", "CamFocus", "CamBehind"):
        assert sim_core.getExposure(cam) == 3.5


def test_a_failing_camera_is_named_in_the_error(sim_core, qtbot, errors, wait_idle):
    sim_core.setProperty("CamBehind", "SimulatedFault", "Error")
    w = FocusStackWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.snap()
    wait_idle(w)
    assert errors and "CamBehind" in errors[-1] and "Snap failed" in errors[-1]


def test_deleting_the_widget_stops_its_worker(sim_core, qtbot):
    w = FocusStackWidget(mmcore=sim_core)
    w.start_live()
    qtbot.waitUntil(lambda: "live:" in w.status.text(), timeout=10_000)
    task = w.runner._task
    w.deleteLater()
    qtbot.waitUntil(lambda: task.done.is_set(), timeout=10_000)


def test_the_widget_shows_on_its_own_as_any_qt_widget(sim_core, qtbot):
    # outside napari a script shows it with Qt's show(); nothing of ours may shadow that
    w = FocusStackWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitUntil(w.isVisible, timeout=2000)
    w.hide()


def test_exposure_is_not_editable_while_auto_exposure_sets_it(sim_core, qtbot):
    w = FocusStackWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    assert w.auto_exposure.value and not w.exposure.enabled  # the simulated rig: auto
    assert "untick" in w.exposure.tooltip
    w.auto_exposure.value = False
    qtbot.waitUntil(lambda: w.exposure.enabled)
    w.auto_exposure.value = True
    qtbot.waitUntil(lambda: not w.exposure.enabled)


def test_a_few_saturated_pixels_are_counted_not_rounded_to_zero_percent():
    from napari_reflao._widgets._focus_stack import saturation_note

    stack = np.zeros((3, 192, 192), np.uint8)
    assert saturation_note(stack) == ""
    stack[1, 5, 7] = 255
    assert saturation_note(stack) == ", <b>1 pixel saturated (0.0009 %)</b>"
    stack[2, :10, :10] = 255
    assert "101 pixels saturated (0.091 %)" in saturation_note(stack)
