"""The fast numpy transforms (issue 29) compute the same optics as the direct DFTs.

The excitation SLM's Fresnel propagation by FFTs and the camera DFTs by real cosine/sine
matrices are checked against closed forms (the matrix DFT written out, a propagated Gaussian,
the Airy pattern, Parseval) and against the transforms used before them
(``fast_transforms = False``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import j1

from napari_reflao.datasets import draw_modulations
from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    Registration,
    Sample,
)

J = 28


def _random_field(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.normal(size=shape) + 1j * rng.normal(size=shape)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def _direct_camera_fields(model: ForwardModel, pupil: np.ndarray) -> np.ndarray:
    """``E_k = sum P(y, x) f_k(y) f_k(x) exp(-2 pi i (u_y y + u_x x)) drho^2 / e0``, written out."""
    p = model.params
    r, u = model.pupil_coords, model.camera_coords
    drho = 2.0 / p.pupil_size_px
    e0 = model.pupil_mask.sum() * drho**2
    planes = []
    for k, delta in enumerate(p.defocus_planes_rad):
        f = np.exp(1j * delta * math.sqrt(3.0) * (2.0 * r**2 - 0.5))
        sx, sy = p.camera_shift_px(k)
        dx = np.exp(-2j * np.pi * np.outer(u + sx * p.camera_pitch, r)) * f
        dy = np.exp(-2j * np.pi * np.outer(u + sy * p.camera_pitch, r)) * f
        planes.append(dy @ pupil @ dx.T * drho**2 / e0)
    return np.stack(planes, axis=1)


@pytest.mark.parametrize(
    "params",
    [
        OpticalParams(pupil_size_px=128),
        # a shifted camera: the plane factors are no longer symmetric in y
        OpticalParams(pupil_size_px=128, camera_shifts_px=((0.0, 0.0), (1.5, -2.0), (0.0, 3.0))),
        # a pitch that makes no FFT (the pruned FFT cannot do it; the real matrices can)
        OpticalParams(pupil_size_px=128, camera_size_px=96, camera_pitch=0.3),
    ],
    ids=["default", "shifted-cameras", "pitch-0.3"],
)
def test_real_matrix_cameras_are_the_dft_written_out(params):
    model = ForwardModel(params, Imperfections.none(), n_modes=J)
    rng = np.random.default_rng(1)
    pupil = _random_field(rng, (3, 128, 128)) * model.pupil_mask
    assert _rel(model.camera_fields(pupil), _direct_camera_fields(model, pupil)) < 1e-12
    single = ForwardModel(params, Imperfections.none(), n_modes=J, precision="single")
    fields = single.camera_fields(pupil.astype(np.complex64))
    assert fields.dtype == np.complex64
    assert _rel(fields, _direct_camera_fields(model, pupil)) < 1e-5


def test_cameras_covering_a_focal_period_keep_the_pupil_energy():
    # 192 camera pixels at pitch 1/4 span the whole period N/2 = 48 of an N = 96 pupil grid:
    # Parseval, sum |E|^2 = (2N)^2 sum |P|^2 drho^4 / e0^2 on every plane (defocus is a phase)
    model = ForwardModel(OpticalParams(pupil_size_px=96), Imperfections.none(), n_modes=J)
    rng = np.random.default_rng(3)
    pupil = _random_field(rng, (2, 96, 96)) * model.pupil_mask
    drho = 2.0 / 96
    e0 = model.pupil_mask.sum() * drho**2
    expected = (2 * 96) ** 2 * (np.abs(pupil) ** 2).sum(axis=(-2, -1)) * drho**4 / e0**2
    energy = (np.abs(model.camera_fields(pupil)) ** 2).sum(axis=(-2, -1))
    assert np.allclose(energy, expected[:, None], rtol=1e-12)


def test_in_focus_camera_of_a_perfect_pupil_is_the_airy_pattern():
    # E(r) = 2 J1(2 pi r) / (2 pi r), r in lambda/NA; a 512 px disk is a round pupil to ~1e-3
    params = OpticalParams(pupil_size_px=512, defocus_planes_rad=(0.0,))
    model = ForwardModel(params, Imperfections.none(), n_modes=J)
    intensity = model.intensity_stack(np.zeros(J), np.zeros(J))[0]
    u = model.camera_coords
    v = 2.0 * np.pi * np.hypot(*np.meshgrid(u, u))
    airy = (2.0 * j1(v) / v) ** 2
    assert np.abs(intensity - airy).max() < 2e-3
    assert intensity.max() == pytest.approx(airy.max(), rel=2e-3)  # the normalisation


def _off_conjugate(offset_mm: float) -> Imperfections:
    ident = Registration(shift_x=0.0, shift_y=0.0, scale=1.0, rotation_deg=0.0)
    return Imperfections(exc_registration=ident, det_registration=ident,
                         exc_slm_offset_mm=offset_mm)


@pytest.mark.parametrize("precision", ["double", "single"])
def test_fft_propagation_equals_the_propagation_matrices(precision):
    model = ForwardModel(OpticalParams(pupil_size_px=128), Imperfections.typical(), n_modes=J,
                         precision=precision)
    s = model.exc_slm_coords.size
    field = _random_field(np.random.default_rng(4), (3, s, s)).astype(model.xp.cdtype)
    fast = model._exc_to_pupil(field)
    prop, prop_t, beam = model._exc_propagator()
    exact = np.asarray(prop @ ((field * beam) @ prop_t)) * model.pupil_mask
    assert fast.dtype == model.xp.cdtype
    assert _rel(fast, exact) < (1e-12 if precision == "double" else 1e-5)
    model.fast_transforms = False
    assert _rel(model._exc_to_pupil(field), exact) < (1e-12 if precision == "double" else 1e-5)


@pytest.mark.parametrize("fast", [True, False])
def test_a_gaussian_beam_propagates_as_fresnel_says(fast):
    # x(r) = exp(-r^2/w^2) per axis, propagated by z in SLM space (transfer exp(-i alpha u^2),
    # alpha = pi lambda z / R^2, u in cycles per pupil radius): (1 + i alpha / (pi^2 w^2))^-1/2
    # exp(-r^2 / (w^2 + i alpha / pi^2)); here alpha / pi^2 is 0.8 w^2 (the width changes)
    w, params = 0.1, OpticalParams(pupil_size_px=128)
    imp = _off_conjugate(440.0)
    model = ForwardModel(params, imp, n_modes=J)
    model.fast_transforms = fast
    alpha = math.pi * params.wavelength_um * 1e-3 * 440.0 / imp.slm_pupil_radius_mm**2
    xs = model.exc_slm_coords
    gauss = np.exp(-(xs[:, None] ** 2 + xs[None, :] ** 2) / w**2)
    pupil = model.excitation_pupil_from_field(gauss)[0]
    r = model.pupil_coords
    a = w**2 + 1j * alpha / math.pi**2
    one_axis = np.exp(-(r**2) / a) / np.sqrt(1.0 + 1j * alpha / (math.pi * w) ** 2)
    expected = np.outer(one_axis, one_axis)
    assert abs(np.sqrt(1.0 + 1j * alpha / (math.pi * w) ** 2)) > 1.1  # the peak falls by 12 %
    assert np.abs(pupil - expected).max() < 1e-9


@pytest.mark.parametrize(("kind", "n"), [("detection", 384), ("coupled", 512)])
def test_full_strength_stacks_agree_with_the_earlier_transforms(kind, n):
    # the paper's recipe at scale 1 on the grids reflao simulate uses for it
    coeffs = draw_modulations(kind, 7, 0, 2, J, 1.0).astype(np.float32)
    model = ForwardModel(OpticalParams(pupil_size_px=n), Imperfections.typical(), J,
                         precision="single")
    fast = model.intensity_stack(coeffs[:, 0], coeffs[:, 1])
    model.fast_transforms = False
    before = model.intensity_stack(coeffs[:, 0], coeffs[:, 1])
    assert _rel(fast, before) < 1e-5


def test_a_zero_excitation_is_computed_once_for_the_batch_with_the_same_numbers():
    model = ForwardModel(OpticalParams(pupil_size_px=128), Imperfections.typical(), J,
                         precision="single")
    det = draw_modulations("detection", 3, 0, 4, J, 0.25)[:, 1]
    exc = np.zeros((4, J))
    calls = []
    original = model._exc_pupil
    model._exc_pupil = lambda field, sample: calls.append(field.shape[0]) or original(field, sample)
    once = model.intensity_stack(exc, det)
    assert calls == [1]  # one excitation, broadcast over the four detection rows
    each = model._intensity(original(model.slm_field(exc, "exc"), None),
                            model.slm_field(det, "det"), None)
    assert once.shape == each.shape == (4, 3, 192, 192)
    assert np.array_equal(once, each)  # a zero phase is exactly 1 whatever the batch
    # a non-zero excitation shared by the rows is computed per row, as before
    calls.clear()
    shared = np.tile(draw_modulations("coupled", 3, 0, 1, J, 0.25)[0, 0], (4, 1))
    model.intensity_stack(shared, det)
    assert calls == [4]
    # one row of each, and a batch against one row, keep their shapes
    assert model.intensity_stack(np.zeros((4, J)), det[:1]).shape == (4, 3, 192, 192)
    assert model.intensity_stack(np.zeros(J), det[0]).shape == (3, 192, 192)


def test_the_point_and_bead_reflectors_see_the_same_excitation_once():
    model = ForwardModel(OpticalParams(pupil_size_px=128), Imperfections.typical(), J)
    det = draw_modulations("detection", 4, 0, 3, J, 0.25)[:, 1]
    exc = np.zeros((3, J))
    for sample in (Sample(reflector="point", guide_star_um=(0.4, -0.2)),
                   Sample(reflector="bead")):
        once = model.intensity_stack(exc, det, sample)
        each = model._intensity(model.excitation_pupil(exc, sample),
                                model.slm_field(det, "det"), sample)
        assert _rel(once, each) < 1e-12
