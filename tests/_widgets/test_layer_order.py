"""The plugin's layers go below the user's own and leave the user's selection alone; each is
in view, the last one too."""

from __future__ import annotations

import numpy as np

from napari_reflao._widgets import CorrectionWidget
from napari_reflao._widgets._common import is_plugin_layer
from napari_reflao._widgets._correction import FOCUS_LAYERS, PREDICTION_LAYERS
from napari_reflao._widgets._view import in_view


def test_the_plugins_layers_go_below_the_users_layers(make_viewer, sim_core, tiny_models, qtbot,
                                                     wait_idle, errors):
    viewer = make_viewer(show=True)
    viewer.window._qt_window.resize(1560, 960)
    mine = viewer.add_image(np.random.default_rng(0).random((64, 64)), name="my image")
    notes = viewer.add_points([[10, 10], [30, 40]], name="my points")
    mine.visible = False
    viewer.layers.selection.active = notes
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.predict_button.clicked.emit(True)
    wait_idle(w, 120_000)
    w.apply_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    names = [layer.name for layer in viewer.layers]  # bottom first
    ours = [n for n in names if is_plugin_layer(viewer.layers[n])]
    for name in (*PREDICTION_LAYERS, *FOCUS_LAYERS, "focus stack: at focus"):
        assert name in ours
    assert names[-2:] == ["my image", "my points"], names  # the user's stay on top, in order
    assert viewer.layers.selection.active is notes  # still the user's choice
    assert set(viewer.layers.selection) == {notes}
    assert not mine.visible  # as the user left it
    qtbot.wait(50)
    for name in (*FOCUS_LAYERS, *PREDICTION_LAYERS):  # in view, the last one too
        assert in_view(viewer, viewer.layers[name]), name


def test_without_user_layers_the_newest_is_selected_as_napari_does(viewer, sim_core,
                                                                  tiny_models, qtbot,
                                                                  wait_idle, errors):
    w = CorrectionWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    w.params.model.value = str(tiny_models["network2"])
    w.predict_button.clicked.emit(True)
    wait_idle(w, 120_000)
    assert not errors
    assert all(is_plugin_layer(layer) for layer in viewer.layers)
    assert viewer.layers.selection.active is viewer.layers[-1]
