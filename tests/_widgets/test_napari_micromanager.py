"""The simulated rig opens in napari-micromanager: a user of that plugin loads the cfg and snaps."""

import numpy as np


def test_sim_config_snaps_in_napari_micromanager(make_napari_viewer, qtbot, monkeypatch):
    from napari_micromanager import MainWindow
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_reflao.devices import load_config

    core = UniMMCore()
    load_config(core, "mm_config/reflao_sim.cfg")
    viewer = make_napari_viewer()
    # the test viewer has no IPython console (napari 0.9 puts a placeholder widget there), into
    # which napari-micromanager 0.3.1 would push its namespace
    monkeypatch.setattr(type(viewer.window._qt_viewer), "console", property(lambda self: None))
    win = MainWindow(viewer, mmcore=core)
    viewer.window.add_dock_widget(win)
    core.snap()
    qtbot.waitUntil(lambda: "preview" in viewer.layers, timeout=5000)
    preview = np.asarray(viewer.layers["preview"].data)
    assert preview.shape == (480, 640)
    assert preview.max() > 100  # the reflected focus of the simulated mirror
    core.unloadAllDevices()
