"""What real rigs have and the ideal simulator lacked, against closed-form cases.

A static aberration of each path, a Gaussian beam on the SLM, camera planes off-centre and at
their own defocus (issue 26).
"""

import dataclasses
import math

import numpy as np
import pytest

from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    Registration,
    Sample,
)

J = 15
SMALL = OpticalParams(pupil_size_px=64, camera_size_px=64)


def mode(j, a, n=J):
    c = np.zeros(n)
    c[j - 1] = a
    return c


def coma_astig():
    c = np.zeros(J)
    c[[4, 6, 7, 10]] = (0.4, -0.3, 0.25, 0.2)  # Z5, Z7, Z8, Z11
    return c


def stack(imp, params=SMALL, exc=None, det=None, sample=None, backend="numpy"):
    model = ForwardModel(params, imp, n_modes=J, backend=backend)
    out = model.intensity_stack(exc if exc is not None else np.zeros(J),
                                det if det is not None else np.zeros(J), sample)
    return model.to_numpy(out)


@pytest.mark.parametrize("offset_mm", [0.0, 25.0])
def test_static_excitation_aberration_acts_as_the_same_pattern_on_a_registered_slm(offset_mm):
    c = coma_astig()
    static = Imperfections(exc_slm_offset_mm=offset_mm, exc_static_rad=tuple(c))
    plain = Imperfections(exc_slm_offset_mm=offset_mm)
    np.testing.assert_allclose(stack(static), stack(plain, exc=c), atol=1e-10)


def test_static_excitation_aberration_stays_in_the_objective_frame_when_the_slm_moves():
    c = coma_astig()
    moved = Registration(shift_x=0.06, shift_y=-0.04, rotation_deg=3.0)
    a = stack(Imperfections(exc_registration=moved, exc_static_rad=tuple(c)))
    b = stack(Imperfections(exc_static_rad=tuple(c)))
    np.testing.assert_allclose(a, b, atol=1e-10)  # a flat SLM shows nothing wherever it lands
    c_moved = stack(Imperfections(exc_registration=moved), exc=c)
    assert np.abs(c_moved - b).max() > 1e-3  # while the same pattern on the SLM does move


def test_static_detection_aberration_is_the_camera_arm_after_the_slm():
    c = coma_astig()
    np.testing.assert_allclose(stack(Imperfections(det_static_rad=tuple(c))),
                               stack(Imperfections(), det=c), atol=1e-10)
    guide = Sample(reflector="point")
    np.testing.assert_allclose(stack(Imperfections(det_static_rad=tuple(c)), sample=guide),
                               stack(Imperfections(), det=c, sample=guide), atol=1e-10)
    bead = Sample(reflector="bead", bead_diameter_um=0.3)
    np.testing.assert_allclose(stack(Imperfections(det_static_rad=tuple(c)), sample=bead),
                               stack(Imperfections(), det=c, sample=bead), atol=1e-10)


def test_mirror_returns_a_static_excitation_aberration_point_inverted():
    # P_ret(rho) = P_exc(-rho): the return sees (-1)^m of the excitation's static phase
    for j in (5, 8, 11, 7):
        m_odd = j in (7, 8)
        static = stack(Imperfections(exc_static_rad=tuple(mode(j, 0.4))))
        np.testing.assert_allclose(
            static, stack(Imperfections(), det=mode(j, -0.4 if m_odd else 0.4)), atol=1e-10)


@pytest.mark.parametrize("waist", [0.7, 1.0, 2.0])
def test_gaussian_beam_on_axis_focus_is_the_closed_form_integral(waist):
    # E(0) = int_0^1 exp(-r^2/w^2) 2 pi r dr / pi = w^2 (1 - exp(-1/w^2)) of the flat beam's
    model = ForwardModel(OpticalParams(pupil_size_px=128, camera_size_px=64),
                         Imperfections(beam_waist=waist), n_modes=J)
    e = complex(model.to_numpy(model.excitation_on_axis(np.zeros(J)))[0])
    expected = waist**2 * (1 - math.exp(-1 / waist**2))
    assert abs(e) ** 2 == pytest.approx(expected**2, rel=5e-3)  # the rim of a 128-px disk


def test_gaussian_beam_widens_the_focus_and_a_wide_one_tends_to_the_flat_top():
    flat = stack(Imperfections())
    np.testing.assert_allclose(stack(Imperfections(beam_waist=50.0)), flat, atol=1e-3)
    u = np.linspace(-1.0, 1.0, 201)  # lambda/NA, through the axis at index 100

    def half_width(waist):
        model = ForwardModel(SMALL, Imperfections(beam_waist=waist), n_modes=J)
        row = np.abs(model.to_numpy(model.excitation_field(np.zeros(J), coords=u))[0, 100]) ** 2
        row = row / row[100]
        return float(u[100:][np.argmax(row[100:] < 0.5)])

    # the flat-top Airy focus: FWHM 0.514 lambda/NA; an apodised pupil widens it
    assert half_width(None) == pytest.approx(0.257, abs=0.011)
    assert half_width(0.6) > half_width(1.0) > half_width(None)


@pytest.mark.parametrize("offset_mm", [0.0, 25.0])
def test_gaussian_beam_reaches_the_off_conjugate_slm_too(offset_mm):
    a = stack(Imperfections(exc_slm_offset_mm=offset_mm, beam_waist=0.8))
    b = stack(Imperfections(exc_slm_offset_mm=offset_mm))
    assert np.abs(a - b).max() > 1e-2


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_a_shifted_camera_sees_the_image_translated_by_whole_pixels(backend):
    c = coma_astig()
    shifts = ((3.0, -2.0), (0.0, 0.0), (-1.0, 4.0))
    shifted = stack(Imperfections.typical(), SMALL.with_(camera_shifts_px=shifts), exc=c,
                    det=0.5 * c, backend=backend)
    plain = stack(Imperfections.typical(), SMALL, exc=c, det=0.5 * c, backend=backend)
    m = SMALL.camera_size_px
    for k, (sx, sy) in enumerate(shifts):
        sx, sy = int(sx), int(sy)
        # camera pixel i samples u_i + s * pitch = u_{i+s}: shifted[i] = plain[i + s]
        ys, yd = slice(max(0, -sy), m - max(0, sy)), slice(max(0, sy), m - max(0, -sy))
        xs, xd = slice(max(0, -sx), m - max(0, sx)), slice(max(0, sx), m - max(0, -sx))
        tol = 1e-10 if backend == "numpy" else 2e-5
        np.testing.assert_allclose(shifted[k][ys, xs], plain[k][yd, xd], atol=tol)


def test_half_a_pixel_shift_puts_a_pixel_on_the_axis_where_the_focus_peaks_at_one():
    half = SMALL.with_(camera_shifts_px=((0.5, 0.5),) * 3)
    img = stack(Imperfections(), half)[1]
    m = SMALL.camera_size_px
    assert img[m // 2 - 1, m // 2 - 1] == pytest.approx(1.0, abs=1e-9)
    assert img.max() == pytest.approx(1.0, abs=1e-9)


def test_a_camera_off_its_nominal_plane_is_a_defocus_of_the_return_pupil():
    # camera plane at delta rad of Z4 = the in-focus camera with delta of Z4 on the detection SLM
    off = SMALL.with_(defocus_planes_rad=(-2.1, 0.15, 1.9))
    a = stack(Imperfections(), off)
    for k, delta in enumerate(off.defocus_planes_rad):
        b = stack(Imperfections(), SMALL.with_(defocus_planes_rad=(0.0,)), det=mode(4, delta))
        np.testing.assert_allclose(a[k], b[0], atol=1e-10)


def test_rig_fields_are_validated_with_messages_that_name_them():
    with pytest.raises(ValueError, match="camera_shifts_px has 2 pairs for 3 camera planes"):
        SMALL.with_(camera_shifts_px=((0, 0), (1, 1)))
    with pytest.raises(ValueError, match="camera_shifts_px must be finite"):
        SMALL.with_(camera_shifts_px=((0, 0), (1, 1), (float("nan"), 0)))
    with pytest.raises(ValueError, match="beam_waist must be a finite number > 0"):
        Imperfections(beam_waist=0.0)
    with pytest.raises(ValueError, match="exc_static_rad must be finite"):
        Imperfections(exc_static_rad=(0.0, float("inf")))
    assert Imperfections(det_static_rad=[3.0, 0.1, 0.0, 0.0]).det_static_rad == (0.0, 0.1)


def test_a_rig_without_the_new_fields_describes_itself_as_before():
    model = ForwardModel(SMALL, Imperfections.typical(), n_modes=J)
    d = model.describe()
    assert "camera_shifts_px" not in d["params"]
    assert set(d["imperfections"]) == {"exc_registration", "det_registration",
                                       "exc_slm_offset_mm", "slm_pupil_radius_mm", "beam_fill"}
    rig = dataclasses.replace(Imperfections.typical(), beam_waist=1.1, det_static_rad=(0, 0.2))
    d2 = ForwardModel(SMALL, rig, n_modes=J).describe()["imperfections"]
    assert d2["beam_waist"] == 1.1 and d2["det_static_rad"] == (0.0, 0.2)


@pytest.mark.parametrize("waist", [0.8, 1.5])
def test_a_flat_wavefront_is_diffraction_limited_for_the_rigs_own_beam(waist):
    from napari_reflao.optics import excitation_strehl, two_photon_signal

    model = ForwardModel(SMALL, Imperfections(beam_waist=waist), n_modes=J)
    assert float(two_photon_signal(model, np.zeros(J))) == pytest.approx(1.0, abs=1e-9)
    assert float(excitation_strehl(model, np.zeros(J))) == pytest.approx(1.0, abs=1e-9)
    # and an aberration still lowers it
    assert float(two_photon_signal(model, mode(5, 0.5))) < 0.9
