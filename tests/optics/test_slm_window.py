"""Each SLM half ends where its pixels do (Imperfections.exc_window / det_window)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    Registration,
    RigProfile,
    SLMWindow,
)
from napari_reflao.slm import SLMGeometry, SLMLayout

J = 15
SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)


def _pattern() -> np.ndarray:
    exc = np.zeros(J)
    exc[[5, 7, 10]] = (0.5, 1.0, -0.4)
    return exc


@pytest.mark.parametrize("offset_mm", [0.0, 25.0])
def test_a_pattern_wholly_beyond_the_halfs_pixels_does_nothing(offset_mm):
    # the light meets no pattern beyond the half: the pupil (and the beam) lie outside
    away = SLMWindow(3.0, 4.0, -1.0, 1.0)
    imp = replace(Imperfections.typical(), exc_slm_offset_mm=offset_mm, exc_window=away)
    m = ForwardModel(SMALL, imp, J)
    np.testing.assert_allclose(m.intensity_stack(_pattern(), None),
                               m.intensity_stack(None, None), atol=1e-12)


def test_a_window_larger_than_the_beam_changes_nothing():
    imp = Imperfections.typical()
    wide = replace(imp, exc_window=SLMWindow(-2, 2, -2, 2), det_window=SLMWindow(-2, 2, -2, 2))
    a = ForwardModel(SMALL, imp, J).intensity_stack(_pattern(), _pattern())
    b = ForwardModel(SMALL, wide, J).intensity_stack(_pattern(), _pattern())
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_half_a_tilt_is_cut_where_the_half_ends():
    # a conjugate detection half ending at x = 0: its tilt acts on the x < 0 half of the pupil
    # only; the pattern's phase there is the tilt's, zero beyond (closed form)
    half = SLMWindow(-2.0, 0.0, -2.0, 2.0)
    imp = replace(Imperfections.none(), det_window=half)
    m = ForwardModel(SMALL, imp, J)
    c = np.zeros(J)
    c[1] = 1.0  # Z2 = 2 x (RMS-normalised tilt)
    phase = np.asarray(m.slm_phase(c, "det")).reshape(64, 64)
    x = np.asarray(m.pupil_coords)[None, :] * np.ones((64, 1))
    inside = np.hypot(x, x.T) <= 1.0
    np.testing.assert_allclose(phase[inside & (x < 0)], 2 * x[inside & (x < 0)], atol=1e-12)
    assert np.all(phase[inside & (x > 0)] == 0.0)


@pytest.mark.parametrize("rotation_deg, flip_x", [(0.0, False), (20.0, False), (-35.0, True)])
def test_the_layouts_window_is_where_its_pixels_are(rotation_deg, flip_x):
    g = SLMGeometry(centre_x_px=300, centre_y_px=500, radius_px=400,
                    rotation_deg=rotation_deg, flip_x=flip_x)
    layout = SLMLayout(exc=g)
    w = layout.pupil_window("exc")
    rows, cols = layout.half_shape
    gen = np.random.default_rng(1)
    x, y = gen.uniform(-2, 2, 4000), gen.uniform(-2, 2, 4000)
    px, py = g.pattern_to_pixel(x, y)
    on_pixels = (px >= 0) & (px <= cols - 1) & (py >= 0) & (py <= rows - 1)
    assert np.array_equal(w.inside(x, y), on_pixels)
    assert 0.2 < on_pixels.mean() < 0.9


def test_a_profile_keeps_its_windows_through_its_file(tmp_path):
    prof = RigProfile.typical().with_slm_windows(SLMLayout())
    assert prof.imperfections.exc_window == SLMLayout().pupil_window("exc")
    back = RigProfile.load(prof.save(tmp_path / "r.rig.json"))
    assert back.imperfections == prof.imperfections
    # and a profile without them describes itself as before
    assert "exc_window" not in RigProfile.typical().imperfections.to_plain()


def test_a_bad_window_is_refused_with_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="x_lo < x_hi"):
        SLMWindow(1.0, -1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        SLMWindow(float("nan"), 1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="SLMWindow or None"):
        Imperfections(exc_window=(0, 1, 0, 1))
    prof = RigProfile.typical().with_slm_windows(SLMLayout())
    path = prof.save(tmp_path / "r.rig.json")
    text = path.read_text().replace('"x_lo"', '"x_low"')
    path.write_text(text)
    with pytest.raises(ValueError, match=r"r\.rig\.json"):
        RigProfile.load(path)


def test_the_window_moves_with_the_registration():
    # a pattern landing 0.1 pupil radii towards -x: its pixels' edge (pattern x = 1) lies at
    # pupil x = 0.9, inside the aperture
    w = SLMWindow(-2.0, 1.0, -2.0, 2.0)
    reg = Registration(shift_x=-0.1)
    m = ForwardModel(SMALL, replace(Imperfections.none(), det_registration=reg, det_window=w), J)
    c = np.zeros(J)
    c[1] = 1.0
    phase = np.asarray(m.slm_phase(c, "det")).reshape(64, 64)
    x = np.asarray(m.pupil_coords)[None, :] * np.ones((64, 1))
    inside = np.hypot(x, x.T) <= 1.0
    xs, _ = reg.to_slm(x, x.T)
    assert np.all(phase[inside & (xs > 1.0)] == 0.0) and np.any(inside & (xs > 1.0))
    assert np.all(phase[inside & (xs < 1.0) & (np.abs(xs) > 0.05)] != 0.0)


def test_the_halfs_edge_is_no_undersampled_phase():
    # a pattern the grid samples well keeps passing the sampling rule when the half's edge
    # cuts it (a real step of the full rim value); an undersampled one is still refused
    from napari_reflao.optics import PhaseStepError

    cut = replace(Imperfections.typical(), exc_window=SLMWindow(-2.0, 0.9, -2.0, 2.0),
                  det_window=SLMWindow(-0.9, 2.0, -2.0, 2.0))
    m = ForwardModel(SMALL, cut, J)
    c = np.zeros(J)
    c[7] = 2.5  # 2.5 rad of coma: 7 rad across the edge, well sampled elsewhere
    m.intensity_stack(c, c)
    with pytest.raises(PhaseStepError):
        m.intensity_stack(40 * c, None)
