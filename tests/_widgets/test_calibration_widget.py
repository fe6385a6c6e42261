from __future__ import annotations

import numpy as np
import pytest

from napari_reflao._widgets import CalibrationWidget
from napari_reflao.correction import load_matrix


def test_centring_finds_and_sets_the_pupil_centre(sim_core, qtbot, wait_idle, errors):
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    assert w.centre_x.value == float(sim_core.getProperty("SLM", "ExcCentreX_px"))
    w.centring_form.steps.value = 3
    w.centring_form.rounds.value = 1
    w.centre()
    wait_idle(w, 60_000)
    assert not errors
    r = w.centring
    assert r.half == "exc" and r.stacks_used == 8
    assert float(sim_core.getProperty("SLM", "ExcCentreX_px")) == r.centre_px[0]
    assert w.centre_x.value == pytest.approx(r.centre_px[0], abs=0.01)
    assert not w.rig.exc_rad.any()  # flat afterwards
    assert "asymmetry" in w.centring_status.text()


def test_the_correspondence_matrix_is_measured_shown_and_saved(sim_core, tiny_models, qtbot,
                                                               wait_idle, tmp_path, errors):
    w = CalibrationWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    # a one-epoch network reads a near-singular matrix: refused, the rig keeps none (issue 30)
    w.matrix_form.model.value = str(tiny_models["network3"])
    w.matrix_form.n_modulations.value = 28
    w.measure()
    wait_idle(w, 60_000)
    assert errors and "near-singular" in errors[-1] and "measured matrix" in errors[-1]
    assert w.matrix is None and w.rig.correspondence is None
    errors.clear()
    w.matrix_form.model.value = "network3"  # the shipped one: a mirror's matrix
    w.matrix_form.n_modulations.value = 40
    with qtbot.waitSignal(w.rig.correspondence_ready, timeout=60_000):
        w.measure()
    wait_idle(w)
    assert not errors
    assert w.matrix.shape == (28, 28) and w.rig.correspondence is w.matrix
    assert w.progress.value == 40
    assert "diag((-1)^m)" in w.matrix_status.text()
    p = w.save(tmp_path / "m.json")
    np.testing.assert_allclose(load_matrix(p, 28), w.matrix)
    w.load(p)
    np.testing.assert_allclose(w.rig.correspondence, load_matrix(p))
