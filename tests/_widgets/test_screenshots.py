"""Screenshots of every widget on the simulated rig, after a real run of each (docs/gui.md).

Written to ``$REFLAO_SCREENSHOT_DIR`` when set (``scripts/screenshots.sh`` sets it to
``docs/images``), else to a temporary folder; always checked for content.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from qtpy.QtGui import QImage

from napari_reflao._widgets import (
    CalibrationWidget,
    CorrectionWidget,
    DatasetWidget,
    FocusStackWidget,
    MicroscopeWidget,
    SLMWidget,
    TrainingWidget,
    aberrated_focus_stack,
)


@pytest.fixture
def shots(tmp_path: Path) -> Path:
    out = Path(os.environ.get("REFLAO_SCREENSHOT_DIR", tmp_path))
    out.mkdir(parents=True, exist_ok=True)
    return out


def _pixels(path: Path) -> np.ndarray:
    img = QImage(str(path)).convertToFormat(QImage.Format.Format_RGB888)
    w, h, bpl = img.width(), img.height(), img.bytesPerLine()
    buf = np.frombuffer(img.constBits().asstring(h * bpl), np.uint8).reshape(h, bpl)
    return buf[:, : 3 * w].reshape(h, w, 3)


def assert_not_blank(path: Path, min_colours: int = 40) -> None:
    px = _pixels(path)
    assert px.shape[0] > 100 and px.shape[1] > 100, path
    assert px.std() > 10, f"{path} is (nearly) uniform"
    colours = np.unique(px.reshape(-1, 3)[:: max(1, px.size // 3 // 200_000)], axis=0)
    assert len(colours) >= min_colours, f"{path}: only {len(colours)} colours"


def _grab(widget, path: Path) -> Path:
    """The widget's content, down to its last visible child (not the empty dock below)."""
    from qtpy.QtCore import QRect, Qt
    from qtpy.QtWidgets import QWidget

    inner = widget.gui.native  # the magicgui Container that holds every part
    children = inner.findChildren(QWidget, options=Qt.FindChildOption.FindDirectChildrenOnly)
    bottom = inner.y() + max((c.geometry().bottom() for c in children if c.isVisible()),
                             default=0)
    h = min(widget.height(), max(bottom + 10, 120))
    widget.grab(QRect(0, 0, widget.width(), h)).save(str(path))
    assert_not_blank(path)
    return path


def _model(name: str, tiny: Path) -> Path:
    """The shipped model when installed (meaningful pictures), else the one-epoch test model."""
    from napari_reflao.network import ModelFileError, resolve_model_path

    try:
        return resolve_model_path(name)
    except ModelFileError:
        return tiny


@pytest.mark.slow
def test_screenshots_of_every_widget(make_viewer, sim_core, tiny_stores, tiny_models,
                                     qtbot, wait_idle, shots, tmp_path, errors, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the rig profile of the shipped config: out/calibration/
    viewer = make_viewer(show=True)
    viewer.window._qt_window.resize(1560, 960)
    widgets = {
        "microscope": MicroscopeWidget(viewer, mmcore=sim_core),
        "focus-stack": FocusStackWidget(viewer, mmcore=sim_core),
        "slm": SLMWidget(viewer, mmcore=sim_core),
        "dataset": DatasetWidget(viewer, mmcore=sim_core),
        "training": TrainingWidget(viewer, mmcore=sim_core),
        "correction": CorrectionWidget(viewer, mmcore=sim_core),
        "calibration": CalibrationWidget(viewer, mmcore=sim_core),
    }
    titles = {"focus-stack": "Focus stack", "slm": "SLM"}
    docks = {
        k: viewer.window.add_dock_widget(w, name=titles.get(k, k.capitalize()), tabify=True)
        for k, w in widgets.items()
    }

    def show(key):
        docks[key].show()
        docks[key].raise_()
        qtbot.wait(100)

    # Microscope: the config is loaded (sim_core); refresh the table as a user would
    show("microscope")
    widgets["microscope"].load()
    wait_idle(widgets["microscope"])
    qtbot.waitUntil(lambda: "AberrationScale" in widgets["microscope"]._sample_controls)
    sample = widgets["microscope"]._sample_controls
    sample["AberrationScale"].value = 0.25  # the demo's sample: 1.5 rad RMS
    sample["AberrationSeed"].value = 0
    sample["LayerDistance_um"].value = 500.0
    qtbot.wait(200)
    _grab(widgets["microscope"], shots / "widget-microscope.png")

    show("focus-stack")
    widgets["focus-stack"].snap()
    wait_idle(widgets["focus-stack"])
    _grab(widgets["focus-stack"], shots / "widget-focus-stack.png")
    viewer.scene.camera.center = (96, 296)  # the three planes
    viewer.scene.camera.zoom = 1.1
    qtbot.wait(300)
    viewer.screenshot(str(shots / "window-focus-stack.png"), canvas_only=False)
    assert_not_blank(shots / "window-focus-stack.png", min_colours=200)

    show("slm")
    slm = widgets["slm"]
    slm._spins[(0, 5)].value = 1.2
    slm._spins[(0, 8)].value = -0.6
    slm._spins[(1, 6)].value = 0.9
    slm._spins[(1, 11)].value = 0.5
    slm.apply()
    wait_idle(slm)
    widgets["focus-stack"].snap()  # the stack through the new pattern
    wait_idle(widgets["focus-stack"])
    _grab(slm, shots / "widget-slm.png")
    viewer.reset_view()
    qtbot.wait(300)
    viewer.screenshot(str(shots / "window-slm.png"), canvas_only=False)
    assert_not_blank(shots / "window-slm.png", min_colours=200)

    show("dataset")
    ds = widgets["dataset"]
    ds.params.n_samples.value = 4
    ds.params.chunk_size.value = 2
    ds.params.kind.value = "coupled"
    ds.params.path.value = tmp_path / "coupled.zarr"
    ds.generate()
    wait_idle(ds)
    _grab(ds, shots / "widget-dataset.png")

    show("training")
    tr = widgets["training"]
    tr.params.dataset.value = tiny_stores["coupled"]
    tr.params.arch_options.value = json.dumps({"dense": 64})
    tr.params.epochs.value = 3
    tr.params.batch_size.value = 2
    tr.params.patience.value = 0
    tr.params.out.value = tmp_path / "run"
    tr.train()
    wait_idle(tr, 120_000)
    _grab(tr, shots / "widget-training.png")

    show("correction")
    corr = widgets["correction"]
    corr.params.model.value = str(_model("network2", tiny_models["network2"]))
    slm.zero()
    wait_idle(slm)
    # a layer of the user's own: the plugin's layers go below it, its selection stays
    mine = viewer.add_points([[96, 96], [96, 296], [96, 496]], name="my notes", size=12,
                             face_color="transparent", border_color="lime")
    viewer.layers.selection.active = mine
    corr.predict()
    wait_idle(corr)
    corr.apply()
    wait_idle(corr)
    _grab(corr, shots / "widget-correction.png")
    viewer.reset_view()
    qtbot.wait(300)
    viewer.screenshot(str(shots / "napari-reflao.png"), canvas_only=False)
    assert_not_blank(shots / "napari-reflao.png", min_colours=200)
    names = [layer.name for layer in viewer.layers]
    assert names[-1] == "my notes" and viewer.layers.selection.active is mine, names

    # prediction from a layer: the sample data, no snap (the phase maps land beside it)
    for layer in list(viewer.layers):
        viewer.layers.remove(layer)
    data, kwargs, _ = aberrated_focus_stack()[0]
    stack = viewer.add_image(data, **kwargs)
    viewer.dims.set_current_step(0, 1)  # the in-focus plane
    corr.source.value = stack
    corr.predict()
    wait_idle(corr)
    viewer.reset_view()
    qtbot.wait(300)
    viewer.screenshot(str(shots / "gui-layer-prediction.png"), canvas_only=False)
    assert_not_blank(shots / "gui-layer-prediction.png", min_colours=200)

    show("calibration")
    cal = widgets["calibration"]
    slm.zero()
    wait_idle(slm)
    # both calibrations want a clean mirror at the focus: the aberrating layer taken away
    sim_core.setProperty("Bench", "AberrationScale", 0.0)
    from dataclasses import replace

    from napari_reflao.optics import OpticalParams, RigProfile

    typical = RigProfile.typical()  # the bench made a rig that differs from typical
    drawn = typical.with_values({"exc_registration.rotation_deg": 2.0,
                                 "defocus_planes_rad[2]": 2.2, "return_static_rad[Z5]": 0.25})
    truth = replace(drawn, params=OpticalParams()).save(tmp_path / "drawn.rig.json")
    sim_core.setProperty("Bench", "RigProfile", str(truth))
    cal.matrix_form.model.value = str(_model("network3", tiny_models["network3"]))
    cal.matrix_form.n_modulations.value = 60
    cal.measure()
    wait_idle(cal, 60_000)
    # the rig profile, a short calibration (the default takes more patterns and parameters)
    cal.calibrate_rig(modes=(4, 5, 6, 7), n_modes=15, n_heldout=4,
                      fit=["det_registration.shift_x", "exc_registration.rotation_deg",
                           "defocus_planes_rad[2]", "return_static_rad[Z5]"])
    wait_idle(cal, 600_000)
    assert cal.rig_table.rowCount() == 4
    _grab(cal, shots / "widget-calibration.png")
    assert not errors
