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


def _toolbar(win) -> dict:
    """What napari-micromanager's toolbar shows: config file, channel, exposure, snap."""
    from pymmcore_widgets import (
        ChannelGroupWidget,
        ChannelWidget,
        ConfigurationWidget,
        DefaultCameraExposureWidget,
        SnapButton,
    )

    channel = win.findChild(ChannelWidget).channel_wdg
    exposure = win.findChild(DefaultCameraExposureWidget)
    return {
        "config": win.findChild(ConfigurationWidget).cfg_LineEdit.text(),
        "channel group": win.findChild(ChannelGroupWidget).currentText(),
        "channel": (channel.isEnabled(), channel.currentText()),
        "exposure": (exposure.isEnabled(), exposure.spinBox.value()),
        "snap": win.findChild(SnapButton).isEnabled(),
    }


def _docked_beside_napari_micromanager(make_napari_viewer, monkeypatch):
    from napari_micromanager import MainWindow
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_reflao._widgets import MicroscopeWidget

    core = UniMMCore()
    viewer = make_napari_viewer()
    monkeypatch.setattr(type(viewer.window._qt_viewer), "console", property(lambda self: None))
    win = MainWindow(viewer, mmcore=core)
    viewer.window.add_dock_widget(win)
    ours = MicroscopeWidget(viewer, mmcore=core)
    viewer.window.add_dock_widget(ours)
    return core, win, ours


def test_loading_in_the_microscope_widget_updates_napari_micromanager_as_its_own_load(
        make_napari_viewer, qtbot, monkeypatch, sim_cfg, errors):
    from pymmcore_widgets import ConfigurationWidget

    cfg = str(sim_cfg.resolve())
    # napari-micromanager's own Load (its toolbar's config box and button) ...
    core, win, _ = _docked_beside_napari_micromanager(make_napari_viewer, monkeypatch)
    assert _toolbar(win)["config"] == ""  # the placeholder "MMConfig_demo.cfg" is greyed
    box = win.findChild(ConfigurationWidget)
    box.cfg_LineEdit.setText(cfg)
    box.load_cfg_Button.click()
    qtbot.waitUntil(lambda: _toolbar(win)["exposure"][0], timeout=10_000)
    qtbot.wait(100)
    own = _toolbar(win)
    core.unloadAllDevices()
    # ... and ours, on a fresh pair: the same toolbar
    core, win, ours = _docked_beside_napari_micromanager(make_napari_viewer, monkeypatch)
    ours.load(cfg)
    qtbot.waitUntil(lambda: not ours.runner.is_busy, timeout=30_000)
    qtbot.waitUntil(lambda: _toolbar(win) == own, timeout=10_000)
    assert own["config"] == cfg
    assert own["exposure"] == (True, core.getExposure("CamFocus")) and own["snap"]
    assert not errors
    core.unloadAllDevices()
