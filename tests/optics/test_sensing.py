"""Claims of the sensing analysis (DESIGN.md section 3, "Identifiability").

Small, fast optics throughout (64 px pupil, 64 px camera, J = 10 or 15): every analysis takes
well under a second.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    Sample,
    parity,
    parity_vector,
)
from napari_reflao.optics.sensing import SensingReport, camera_jacobian, sensing_analysis

PARAMS = OpticalParams(pupil_size_px=64, camera_size_px=64)
J = 10


def _draw(seed: int, n_modes: int, rms_rad: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = np.zeros(n_modes)
    c[1:] = rng.standard_normal(n_modes - 1)
    return c * rms_rad / np.linalg.norm(c)


EXC0 = _draw(1, J, 0.3)  # a small, generic operating point (radians RMS)
DET0 = _draw(2, J, 0.3)
LAYER = _draw(3, J, 2.0)  # a layer of 2 rad RMS


def _model(imperfections: Imperfections, n_modes: int = J) -> ForwardModel:
    return ForwardModel(PARAMS, imperfections, n_modes)


def _registration_only() -> Imperfections:
    typ = Imperfections.typical()
    return Imperfections(
        exc_registration=typ.exc_registration, det_registration=typ.det_registration
    )


@pytest.fixture(scope="module")
def ideal() -> SensingReport:
    return sensing_analysis(_model(Imperfections.none()), EXC0, DET0)


@pytest.fixture(scope="module")
def typical() -> SensingReport:
    return sensing_analysis(_model(Imperfections.typical()), EXC0, DET0)


@pytest.fixture(scope="module")
def layer() -> SensingReport:
    sample = Sample(layer_rad=LAYER, layer_distance_um=500.0)
    return sensing_analysis(_model(Imperfections.none()), EXC0, DET0, sample)


def _seps(report: SensingReport, *, skip_tilt: bool = False) -> np.ndarray:
    return np.array([m.separability for m in report.modes if not (skip_tilt and m.j in (2, 3))])


# ----------------------------------------------------------------------------- the Jacobian
def test_jacobian_has_one_column_per_coefficient_and_piston_is_invisible() -> None:
    jac = camera_jacobian(_model(Imperfections.typical()), EXC0, DET0)
    assert jac.shape == (PARAMS.n_planes * 64 * 64, 2 * J)
    assert np.all(jac[:, 0] == 0) and np.all(jac[:, J] == 0)
    assert np.all(np.linalg.norm(np.delete(jac, [0, J], axis=1), axis=0) > 0.1)


def test_batched_jacobian_equals_one_coefficient_at_a_time_differences() -> None:
    model = _model(Imperfections.typical())
    h = 1e-3
    jac = camera_jacobian(model, EXC0, DET0, step_rad=h, chunk_size=6)
    for col in (1, 4, J + 2, 2 * J - 1):
        e_p, e_m, d_p, d_m = EXC0.copy(), EXC0.copy(), DET0.copy(), DET0.copy()
        if col < J:
            e_p[col] += h
            e_m[col] -= h
        else:
            d_p[col - J] += h
            d_m[col - J] -= h
        direct = (model.intensity_stack(e_p, d_p) - model.intensity_stack(e_m, d_m)) / (2 * h)
        np.testing.assert_allclose(jac[:, col], direct.ravel(), rtol=0, atol=1e-12)


def test_jacobian_does_not_depend_on_chunking_or_model_precision() -> None:
    model = _model(Imperfections.typical())
    ref = camera_jacobian(model, EXC0, DET0)
    np.testing.assert_array_equal(camera_jacobian(model, EXC0, DET0, chunk_size=5), ref)
    single = ForwardModel(PARAMS, Imperfections.typical(), J, precision="single")
    np.testing.assert_array_equal(camera_jacobian(single, EXC0, DET0), ref)  # rebuilt as double


def test_finite_differences_converge_quadratically() -> None:
    model = _model(Imperfections.typical())
    ref = camera_jacobian(model, EXC0, DET0, step_rad=1e-5)
    norms = np.linalg.norm(ref, axis=0)[1:J]
    err3 = np.linalg.norm(camera_jacobian(model, EXC0, DET0, step_rad=1e-3) - ref, axis=0)[1:J]
    err2 = np.linalg.norm(camera_jacobian(model, EXC0, DET0, step_rad=1e-2) - ref, axis=0)[1:J]
    assert np.max(err3 / norms) < 5e-6  # ~1.2 step^2: the basis of the default rtol 1e-5
    assert 50 < np.median(err2 / err3) < 200


# ----------------------------------------------------------------------------- ideal instrument
def test_ideal_mirror_excitation_column_is_parity_times_detection_column() -> None:
    for exc, det in ((None, None), (EXC0, DET0)):
        jac = camera_jacobian(_model(Imperfections.none()), exc, det)
        signs = parity_vector(J)
        for j in range(2, J + 1):
            e, d = jac[:, j - 1], jac[:, J + j - 1]
            assert np.linalg.norm(e - signs[j - 1] * d) < 1e-9 * np.linalg.norm(e), j


def test_ideal_mirror_cannot_separate_excitation_from_detection(ideal: SensingReport) -> None:
    assert ideal.null_space_dim >= J - 1
    assert ideal.rank == J - 1
    for m in ideal.modes:
        assert m.pairwise_separability < 1e-9
        assert m.separability < 1e-9
        assert not m.separable
    assert all(s.n_separable == 0 for s in ideal.parity_summary)


def test_ideal_null_space_is_excitation_minus_parity_times_detection(ideal: SensingReport) -> None:
    # every invisible change is c_exc_j = -(-1)^m c_det_j, mode by mode: same return phase
    signs = np.array([parity(j) for j in range(2, J + 1)], dtype=float)
    null = np.array(ideal.null_space)
    assert null.shape == (J - 1, 2 * (J - 1))
    np.testing.assert_allclose(null[:, : J - 1], -signs * null[:, J - 1 :], atol=1e-8)


def test_ideal_mirror_still_senses_every_mode_of_the_return_phase_at_zero() -> None:
    report = sensing_analysis(_model(Imperfections.none()))  # operating point exactly zero
    assert report.rank_exc == J - 1 and report.rank_det == J - 1
    assert report.rank == J - 1


def test_in_focus_plane_alone_is_blind_to_even_modes_at_zero_aberration() -> None:
    # to first order; the +/-2 rad defocused planes are what sense them
    jac = camera_jacobian(_model(Imperfections.none()), None, None)
    m2 = 64 * 64
    planes = [jac[k * m2 : (k + 1) * m2] for k in range(PARAMS.n_planes)]
    assert PARAMS.defocus_planes_rad[1] == 0.0
    for j in range(2, J + 1):
        col = J + j - 1  # detection column
        in_focus = np.linalg.norm(planes[1][:, col])
        defocused = min(np.linalg.norm(planes[0][:, col]), np.linalg.norm(planes[2][:, col]))
        assert defocused > 0.05
        if parity(j) > 0:
            assert in_focus < 1e-9 * defocused, j
        else:
            assert in_focus > 0.05, j


def test_nothing_in_the_pupil_plane_or_after_it_separates_the_paths() -> None:
    # sample aberrations and a layer applied in the pupil, a defocused mirror, a pinhole: all act
    # on the combined return pupil (or identically on both passes)
    sample = Sample(
        exc_rad=_draw(4, J, 0.5), det_rad=_draw(5, J, 0.5), layer_rad=LAYER, mirror_z_um=0.5
    )
    pinhole = ForwardModel(PARAMS.with_(pinhole_diameter=2.0), Imperfections.none(), J)
    for model in (_model(Imperfections.none()), pinhole):
        report = sensing_analysis(model, EXC0, DET0, sample)
        assert report.null_space_dim == J - 1
        assert np.max(_seps(report)) < 1e-9


# ----------------------------------------------------------------------------- broken symmetry
def test_mis_registration_alone_barely_separates_complete_radial_orders() -> None:
    # a shifted, scaled, rotated Zernike of order n is a combination of modes of order <= n: with
    # complete orders (J = 10: n <= 3) the exc half is an invertible linear remap of the det half.
    # Only the SLM pattern held at its rim value where the halves' pupils do not overlap differs.
    report = sensing_analysis(_model(_registration_only()), EXC0, DET0)
    pairs = np.array([m.pairwise_separability for m in report.modes if m.j > 3])
    assert np.min(pairs) > 0.04  # the pairs themselves differ by a few percent ...
    assert np.median(_seps(report)) < 1e-4  # ... but not from all other columns together


def test_typical_imperfections_make_every_mode_weakly_separable(
    typical: SensingReport, ideal: SensingReport
) -> None:
    assert typical.null_space_dim < ideal.null_space_dim
    assert typical.null_space_dim == 0
    seps = _seps(typical, skip_tilt=True)
    assert np.min(seps) > 1e-4  # ideal: ~1e-13
    assert np.median(seps) > 5e-4
    assert np.max(seps) < 0.1  # ... but weakly: no mode reaches the default threshold
    for path in ("exc", "det"):
        for par in ("even", "odd"):
            s = typical.summary(path, par)
            assert s.median_separability > 3e-4
            assert s.median_pairwise_separability > 0.04
            assert s.n_separable == 0


def test_tip_and_tilt_are_the_least_separable_modes_on_a_plane_mirror(
    typical: SensingReport,
) -> None:
    # a tilted excitation beam comes back from the mirror as a tilted beam
    for path in ("exc", "det"):
        tilt = max(typical.mode(j, path).separability for j in (2, 3))
        others = min(m.separability for m in typical.modes if m.path == path and m.j > 3)
        assert tilt < others


def test_off_conjugate_excitation_slm_separates_more_the_further_it_is() -> None:
    med = []
    for offset_mm in (25.0, 100.0):
        report = sensing_analysis(_model(Imperfections(exc_slm_offset_mm=offset_mm)), EXC0, DET0)
        assert report.null_space_dim == 0
        med.append(np.median(_seps(report, skip_tilt=True)))
    assert med[0] > 5e-4
    assert 2.5 < med[1] / med[0] < 6  # about proportional to the offset (Fresnel number)


def test_finite_layer_separates_where_a_pupil_plane_layer_cannot(layer: SensingReport) -> None:
    pupil = sensing_analysis(_model(Imperfections.none()), EXC0, DET0, Sample(layer_rad=LAYER))
    assert pupil.null_space_dim == J - 1
    assert layer.null_space_dim == 0
    assert np.min(_seps(layer, skip_tilt=True)) > 3e-4
    assert np.median(_seps(layer)) > 5e-4


def test_combined_return_phase_is_sensed_far_better_than_its_split(typical: SensingReport) -> None:
    for m in typical.modes:
        assert m.crb_rad is not None and m.crb_one_path_rad is not None
        assert m.crb_one_path_rad < 0.05  # radians, from one noisy 8-bit stack
        assert m.crb_rad > 10 * m.crb_one_path_rad


# ----------------------------------------------------------------------------- the report
def test_report_is_plain_json_and_readable(typical: SensingReport) -> None:
    d = json.loads(json.dumps(typical.to_dict(), allow_nan=False))
    assert d["n_modes"] == J
    assert len(d["modes"]) == 2 * (J - 1) == len(d["columns"]) == len(d["singular_values"])
    assert d["columns"][0] == "exc Z2" and d["columns"][-1] == f"det Z{J}"
    assert {s["parity"] for s in d["parity_summary"]} == {"even", "odd"}
    assert d["config"]["imperfections"]["exc_slm_offset_mm"] == 25.0
    sv = d["singular_values"]
    assert sv == sorted(sv, reverse=True)
    text = typical.to_text()
    assert "exc" in text and "det" in text and f"rank {typical.rank}" in text
    assert len([ln for ln in text.splitlines() if ln.strip().startswith("7 (3, -1)")]) == 1


def test_parity_summaries_group_modes_by_inversion_parity(typical: SensingReport) -> None:
    even = typical.summary("exc", "even").modes
    odd = typical.summary("det", "odd").modes
    assert even == (4, 5, 6)
    assert odd == (2, 3, 7, 8, 9, 10)
    with pytest.raises(ValueError, match="no mode"):
        typical.mode(1, "exc")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rtol": 1e-7}, "finite-difference resolution"),
        ({"rtol": 0.0}, "rtol"),
        ({"threshold": 2.0}, "threshold"),
        ({"step_rad": -1e-3}, "step_rad"),
        ({"exc_rad": np.zeros((2, J))}, "1-D"),
        ({"exc_rad": np.zeros(J + 1)}, "n_modes"),
        ({"det_rad": np.full(J, np.nan)}, "NaN"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        sensing_analysis(_model(Imperfections.none()), **kwargs)


def test_a_single_mode_model_has_nothing_to_analyse() -> None:
    with pytest.raises(ValueError, match="n_modes >= 2"):
        sensing_analysis(ForwardModel(PARAMS, Imperfections.none(), 1))
