"""Every widget follows the config loaded into its core, whoever loads it."""

from __future__ import annotations

import pytest
from qtpy.QtWidgets import QLabel

from napari_reflao._widgets import (
    CalibrationWidget,
    CorrectionWidget,
    FocusStackWidget,
    SLMWidget,
)


def says_no_microscope(widget) -> list[str]:
    return [label.text() for label in widget.findChildren(QLabel)
            if "no microscope" in label.text()]


def device_buttons(w) -> list:
    """The controls that need the microscope, per widget."""
    return {
        # (and the exposure, when auto exposure is off: test_focus_stack_widget)
        FocusStackWidget: lambda: [w.snap_button, w.live_button],
        SLMWidget: lambda: [w.apply_button, w.read_button],
        CorrectionWidget: lambda: [w.predict_button, w.loop_button],
        CalibrationWidget: lambda: [w.centre_button, w.measure_button, w.centre_x, w.centre_y],
    }.get(type(w), list)()


@pytest.mark.parametrize("loader", ["the core", "the Microscope widget"])
def test_every_widget_follows_a_config_loaded_elsewhere(core, qtbot, wait_idle, sim_cfg, errors,
                                                        loader, widget_classes):
    widgets = [cls(mmcore=core) for cls in widget_classes]
    for w in widgets:
        qtbot.addWidget(w)
    before = {type(w).__name__ for w in widgets if says_no_microscope(w)}
    assert before == {"MicroscopeWidget", "FocusStackWidget", "SLMWidget", "CalibrationWidget"}
    assert not any(c.enabled for w in widgets for c in device_buttons(w))
    # a grey control says why (issue 27)
    assert all("load a config" in (c.tooltip or "") for w in widgets for c in device_buttons(w))

    if loader == "the core":  # a script, a console or napari-micromanager
        core.loadSystemConfiguration(str(sim_cfg))
    else:
        widgets[0].load(sim_cfg)
        wait_idle(widgets[0])
    qtbot.waitUntil(lambda: not any(says_no_microscope(w) for w in widgets), timeout=10_000)
    assert all(c.enabled for w in widgets for c in device_buttons(w))
    cal = widgets[-1]
    assert cal.centre_x.value == float(core.getProperty("SLM", "ExcCentreX_px"))
    assert "reflao_sim.cfg" in widgets[0].status.text()  # the file, whoever loaded it
    assert not errors

    core.unloadAllDevices()  # and back: nothing to drive
    qtbot.waitUntil(lambda: all(says_no_microscope(widgets[k]) for k in (0, 1, 2, 6)),
                    timeout=10_000)
    assert not any(c.enabled for w in widgets for c in device_buttons(w))
