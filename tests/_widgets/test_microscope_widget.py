from __future__ import annotations

from pathlib import Path

from napari_reflao._widgets import MicroscopeWidget


def test_loading_the_default_config_lists_the_devices(viewer, core, qtbot, errors, wait_idle,
                                                      sim_cfg):
    w = MicroscopeWidget(viewer, mmcore=core)
    viewer.window.add_dock_widget(w)
    assert Path(w.params.text("config")) == sim_cfg.resolve()
    w.load()
    wait_idle(w)
    qtbot.waitUntil(lambda: w.devices.rowCount() == 6)
    labels = {w.devices.item(r, 0).text() for r in range(w.devices.rowCount())}
    # the sim config's two-photon detector (issue 16) is a device of the rig too
    assert labels == {"Bench", "SLM", "CamBefore", "CamFocus", "CamBehind", "TwoPhoton"}
    assert "CamBefore, CamFocus, CamBehind" in w.status.text()
    assert w.rig.microscope is not None and w.rig.microscope.stack_shape == (3, 192, 192)
    assert not errors


def test_the_sample_is_edited_through_the_bench_properties(core, qtbot, wait_idle, sim_cfg):
    w = MicroscopeWidget(mmcore=core)
    qtbot.addWidget(w)
    w.load(sim_cfg)
    wait_idle(w)
    qtbot.waitUntil(lambda: "AberrationScale" in w._sample_controls)
    w._sample_controls["AberrationScale"].value = 0.2
    assert float(core.getProperty("Bench", "AberrationScale")) == 0.2
    # and the other way round: a property set elsewhere shows in the form
    core.setProperty("Bench", "AberrationSeed", 7)
    qtbot.waitUntil(lambda: w._sample_controls["AberrationSeed"].value == 7)


def test_a_broken_config_is_reported_with_file_and_line(core, qtbot, tmp_path, errors, wait_idle):
    bad = tmp_path / "bad.cfg"
    bad.write_text("Property,Core,Initialize,0\n#py pyDevice,SLM,napari_reflao.devices,NoSuchSLM\n")
    w = MicroscopeWidget(mmcore=core)
    qtbot.addWidget(w)
    w.load(bad)
    wait_idle(w)
    assert errors and f"{bad}:2" in errors[-1] and "NoSuchSLM" in errors[-1]
    assert "not loaded" in w.status.text()
    assert w.rig.microscope is None


def test_the_widgets_default_to_the_shared_core(core, qtbot):
    w = MicroscopeWidget()
    qtbot.addWidget(w)
    assert w.core is core


def test_a_refresh_after_the_devices_were_unloaded_says_so(core, qtbot, wait_idle, sim_cfg,
                                                            errors):
    # core.unloadAllDevices() gives its notice late (from the core's callback thread): a refresh
    # queued before it finds the microscope of the last config without its devices (CI, stop 35)
    w = MicroscopeWidget(mmcore=core)
    qtbot.addWidget(w)
    w.load(sim_cfg)
    wait_idle(w)
    qtbot.waitUntil(lambda: "Bench" in w.status.text())
    core.events.systemConfigurationLoaded.disconnect(w.rig._on_config_loaded)  # the late notice
    try:
        core.unloadAllDevices()
        assert w.rig._microscope is not None  # nothing rebuilt it yet ...
        assert w.rig.microscope is None  # ... but the rig knows it has no devices
        assert "devices were unloaded" in w.rig.problem
        w._refresh()
        assert "devices were unloaded" in w.status.text()
        assert w.devices.rowCount() == 0 and not w._sample_controls
        assert not errors
    finally:
        core.events.systemConfigurationLoaded.connect(w.rig._on_config_loaded)
