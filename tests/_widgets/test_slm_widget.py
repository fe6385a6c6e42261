from __future__ import annotations

import numpy as np
import pytest

from napari_reflao._widgets import SLMWidget
from napari_reflao._widgets._slm import PHASE_COLORMAP
from napari_reflao.slm import load_coefficients, save_coefficients


def test_applied_coefficients_reach_the_slm_and_the_phase_layers(viewer, sim_core, qtbot,
                                                                 wait_idle, errors):
    w = SLMWidget(viewer, mmcore=sim_core)
    viewer.window.add_dock_widget(w)
    exc_layer, det_layer = (viewer.layers[n] for n in w.layer_names)
    assert exc_layer.colormap.name == PHASE_COLORMAP
    assert np.nanmax(exc_layer.data) == 0  # flat SLM after loading (NaN outside the pupil)
    w._spins[(0, 4)].value = 1.5  # excitation defocus
    w._spins[(1, 7)].value = -0.8  # detection coma
    w.apply()
    wait_idle(w)
    assert w.rig.exc_rad[3] == 1.5 and w.rig.det_rad[6] == -0.8
    assert viewer.layers[w.layer_names[0]] is exc_layer  # updated in place
    assert np.nanmax(exc_layer.data) - np.nanmin(exc_layer.data) > 1
    assert np.nanmax(det_layer.data) - np.nanmin(det_layer.data) > 1
    frame = sim_core.getSLMImage()
    assert frame[:, :960].std() > 1 and frame[:, 960:].std() > 1
    w.zero()
    wait_idle(w)
    assert not w.rig.exc_rad.any() and not w.rig.det_rad.any()
    assert not sim_core.getSLMImage().any()
    assert not errors


def test_read_back_recovers_a_pattern_displayed_by_a_script(sim_core, qtbot, wait_idle):
    w = SLMWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    exc = np.zeros(28)
    exc[5] = 0.7
    w.rig.microscope.display(exc, None)  # behind the widgets' back
    w.read_back()
    wait_idle(w)
    got, _ = w.coefficients()
    assert got[5] == pytest.approx(0.7, abs=0.02)


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_the_editor_saves_and_loads_coefficient_files(tmp_path, suffix, core, qtbot):
    exc, det = np.zeros(28), np.zeros(28)
    exc[10], det[3] = 2.0, -1.0
    p = save_coefficients(tmp_path / f"c{suffix}", exc, det)  # round trip: tests/test_slm.py
    w = SLMWidget(mmcore=core)  # no config loaded: the editor still works
    qtbot.addWidget(w)
    w.load(p, apply=False)
    np.testing.assert_allclose(w.coefficients()[0], exc)
    w.save(tmp_path / f"again{suffix}")
    np.testing.assert_allclose(load_coefficients(tmp_path / f"again{suffix}")[1], det)


def test_apply_on_edit_ends_with_the_latest_edit(sim_core, qtbot, wait_idle, errors):
    w = SLMWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.params.apply_on_edit.value = True
    for v in (0.2, 0.4, 0.6, 0.8, 1.0):  # faster than the SLM settles
        w._spins[(0, 4)].value = v
    qtbot.waitUntil(lambda: not w.runner.is_busy and not w._pending, timeout=10_000)
    qtbot.wait(50)
    wait_idle(w)
    assert w.rig.exc_rad[3] == 1.0 and w.coefficients()[0][3] == 1.0
    assert not errors
