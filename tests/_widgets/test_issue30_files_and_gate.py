"""Issue 30 in the SLM and Correction widgets: one sign convention, nothing clipped, the gate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from napari_reflao._widgets import CorrectionWidget, SLMWidget
from napari_reflao.slm import load_coefficients, save_coefficients


def _pattern():
    exc, det = np.zeros(28), np.zeros(28)
    exc[3], exc[4] = 0.5, -0.3  # Z4, Z5 of an SLM pattern (a correction)
    det[5] = 0.2
    return exc, det


def test_the_same_pattern_saved_as_json_and_npy_loads_as_the_same_estimate(core, qtbot,
                                                                            tmp_path, errors):
    slm = SLMWidget(mmcore=core)
    qtbot.addWidget(slm)
    slm.set_coefficients(*_pattern())
    slm.save(tmp_path / "slm.json")
    slm.save(tmp_path / "slm.npy")
    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    got = []
    for name in ("slm.json", "slm.npy"):
        w.load(tmp_path / name)
        got.append((w.estimate.exc_rad.copy(), w.estimate.det_rad.copy()))
    _, det = _pattern()
    for e, d in got:  # both: the negated pattern (today the .npy loaded as +0.5, -0.3)
        np.testing.assert_allclose(e[3:5], [-0.5, 0.3])
        np.testing.assert_allclose(d, -det)
    assert not errors


@pytest.mark.parametrize("suffix", [".json", ".npy"])
def test_a_saved_prediction_loads_back_as_the_same_prediction(core, qtbot, tmp_path, suffix):
    from napari_reflao.correction import Estimate

    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    exc, det = _pattern()
    w.show_estimate(Estimate(exc, det))
    p = w.save(tmp_path / f"prediction{suffix}")
    w.load(p)
    np.testing.assert_allclose(w.estimate.exc_rad, exc)
    np.testing.assert_allclose(w.estimate.det_rad, det)
    if suffix == ".npy":  # an SLM pattern: the correction, which the SLM widget displays
        np.testing.assert_allclose(load_coefficients(p)[0], -exc)


def test_the_slm_widget_refuses_a_file_beyond_its_editor_instead_of_clipping(core, qtbot,
                                                                             tmp_path):
    exc = np.zeros(28)
    exc[3] = 80.0  # Z4 = 80 rad: the editor holds +/-50
    p = save_coefficients(tmp_path / "big.json", exc, np.zeros(28))
    w = SLMWidget(mmcore=core)
    qtbot.addWidget(w)
    with pytest.raises(ValueError, match=r"Z4 is 80 rad.*50 rad: not loaded"):
        w.load(p, apply=False)
    assert not w.coefficients()[0].any()  # nothing clipped into the editor


def test_the_slm_widget_refuses_a_prediction_and_a_matrix(core, qtbot, tmp_path):
    from napari_reflao.correction import save_matrix

    w = SLMWidget(mmcore=core)
    qtbot.addWidget(w)
    p = save_coefficients(tmp_path / "p.json", [0, 0, 0, 1.0], [0.0], content="prediction")
    with pytest.raises(ValueError, match=r"prediction.*Correction widget"):
        w.load(p, apply=False)
    m = save_matrix(np.diag(np.where(np.arange(28) % 2, 1.0, -1.0)), tmp_path / "m.json")
    with pytest.raises(ValueError, match="correspondence matrix"):
        w.load(m, apply=False)  # today: read as flat, and "displayed"
    (tmp_path / "empty.json").write_text("{}")
    with pytest.raises(ValueError, match="neither exc_rad nor det_rad"):
        w.load(tmp_path / "empty.json", apply=False)
    assert not w.coefficients()[0].any()


def test_slm_apply_beyond_the_gate_is_refused_and_the_slm_keeps_what_it_showed(
        sim_core, qtbot, wait_idle, errors):
    w = SLMWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    displays = w.rig.microscope.counts.slm_displays
    w._spins[(0, 4)].value = 20.0  # 20 rad of defocus: within the editor, beyond 8 rad a mode
    w.apply()
    wait_idle(w)
    assert errors and "refused before the SLM" in errors[-1] and "Z4 is 20 rad" in errors[-1]
    assert w.rig.microscope.counts.slm_displays == displays
    assert not w.rig.exc_rad.any() and not w.coefficients()[0].any()  # the editor: the SLM's
    from napari_reflao.correction import CorrectionBounds

    w.bounds = CorrectionBounds(max_mode_rad=25.0, max_rms_rad=25.0)  # a rig that needs more
    w._spins[(0, 4)].value = 20.0
    w.apply()
    wait_idle(w)
    assert w.rig.exc_rad[3] == 20.0


def test_correction_apply_of_an_implausible_estimate_is_refused(sim_core, qtbot, wait_idle,
                                                                errors, tmp_path):
    p = tmp_path / "huge.json"
    c = np.zeros(28)
    c[4] = 1e4  # a broken model's output saved as a prediction
    p.write_text(json.dumps({"kind": "napari-reflao SLM coefficients", "content": "prediction",
                             "exc_rad": c.tolist(), "det_rad": [0.0]}))
    w = CorrectionWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    w.load(p)
    before = w.rig.microscope.counts.slm_displays
    w.apply_button.clicked.emit(True)
    wait_idle(w)
    assert errors and "refused before the SLM" in errors[-1]
    assert w.rig.microscope.counts.slm_displays == before and not w.rig.exc_rad.any()
