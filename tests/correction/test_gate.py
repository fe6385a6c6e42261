"""Issue 30 (classes A, B): nothing implausible reaches the SLM; every argument checked first.

Each test counts what the microscope did (frames, SLM displays) up to the refusal: nothing.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from napari_reflao.correction import (
    DEFAULT_BOUNDS,
    CorrectionBounds,
    Corrector,
    IllConditionedMatrixError,
    ImplausibleCorrectionError,
    TwoPhotonSignal,
    check_correction,
    check_correspondence_matrix,
    hybrid_correct,
    hybrid_min_frames,
    load_matrix,
    loop_and_search,
    loop_and_search_min_frames,
    max_phase_step_rad_per_px,
    save_matrix,
    search_min_frames,
)
from napari_reflao.optics import parity_vector

J = 11
SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"


class CountingScope:
    """A microscope that counts its stacks and SLM displays; its network is ``predict``."""

    def __init__(self, layout=None, two_photon=None):
        self.exc, self.det = np.zeros(J), np.zeros(J)
        self.snaps = self.displays = self.frames = 0
        self.layout = layout
        self.two_photon = two_photon
        self.output = np.zeros(J)
        self.sigma = None

    @property
    def exc_rad(self):
        return self.exc.copy()

    @property
    def det_rad(self):
        return self.det.copy()

    def display(self, exc, det):
        self.displays += 1
        self.exc = np.zeros(J) if exc is None else np.asarray(exc, float)
        self.det = np.zeros(J) if det is None else np.asarray(det, float)

    def snap_stack(self):
        self.snaps += 1
        stack = np.full((3, 16, 16), 2, np.uint8)
        stack[:, 8, 8] = 200
        return stack

    def snap_two_photon(self):
        self.frames += 1
        return np.full((16, 16), 100, np.uint16)

    def predict(self, stacks):
        k = len(stacks)
        out = {"exc": np.tile(self.output + self.exc, (k, 1)),
               "det": np.tile(self.output + self.det, (k, 1))}
        if self.sigma is not None:
            out["exc_sigma"] = out["det_sigma"] = np.tile(self.sigma, (k, 1))
        return out


def _untouched(scope):
    assert scope.displays == 0 and not scope.exc.any() and not scope.det.any()


# ------------------------------------------------------------------ class A: the gate
@pytest.mark.parametrize("matrix", [1e-9 * np.eye(J), np.zeros((J, J))], ids=["1e-9 I", "zeros"])
def test_a_near_singular_or_zero_matrix_is_refused_before_any_frame(matrix):
    scope = CountingScope()
    with pytest.raises(IllConditionedMatrixError, match=r"singular|all zeros"):
        Corrector(scope, scope.predict, mode="guide_star", mapping="matrix", matrix=matrix,
                  n_modes=J, outputs=("det",))
    assert scope.snaps == 0
    _untouched(scope)


def test_the_matrix_message_names_its_condition_number_and_scale():
    with pytest.raises(IllConditionedMatrixError, match=r"singular value 1e-09.*condition"):
        check_correspondence_matrix(1e-9 * np.eye(J))
    m = np.diag(parity_vector(J))
    m[5, 5] = 1e-4  # one mode nearly unobservable
    with pytest.raises(IllConditionedMatrixError, match=r"condition number 1e\+04"):
        check_correspondence_matrix(m)
    # a mirror's matrix, measured with some noise, passes
    rng = np.random.default_rng(0)
    check_correspondence_matrix(np.diag(parity_vector(J)) + rng.normal(0, 0.05, (J, J)))


def test_a_near_singular_matrix_file_is_refused_when_loaded_and_never_written(tmp_path):
    p = tmp_path / "matrix.json"
    p.write_text(json.dumps({"kind": "napari-reflao correspondence matrix", "J": J,
                             "matrix": (1e-9 * np.eye(J)).tolist()}))
    with pytest.raises(IllConditionedMatrixError, match=r"matrix\.json.*condition number"):
        load_matrix(p)
    with pytest.raises(IllConditionedMatrixError, match="not written"):
        save_matrix(np.zeros((J, J)), tmp_path / "zeros.json")
    assert not (tmp_path / "zeros.json").exists()


def test_a_broken_output_layer_is_refused_before_the_slm():
    scope = CountingScope()
    scope.output[3] = 1e4  # a model whose output layer gives 1e4 rad of defocus
    corr = Corrector(scope, scope.predict, n_modes=J, uncertainty_threshold=None)
    with pytest.raises(ImplausibleCorrectionError, match=r"Z4 is -1e\+04 rad.*8 rad a mode"):
        corr.correct()
    _untouched(scope)
    assert corr.last_applied is None and not corr._undo
    with pytest.raises(ImplausibleCorrectionError, match="output layer"):
        corr.closed_loop(3)
    _untouched(scope)


def test_the_guide_star_matrix_path_names_the_matrix_as_the_likely_cause():
    scope = CountingScope()
    m = np.diag(parity_vector(J)) * 0.2  # accepted (singular values 0.2) ...
    scope.output[4] = 3.0  # ... and a 3 rad estimate it maps to 15 rad
    corr = Corrector(scope, scope.predict, mode="guide_star", mapping="matrix", matrix=m,
                     n_modes=J, outputs=("det",), uncertainty_threshold=None)
    with pytest.raises(ImplausibleCorrectionError, match="correspondence matrix"):
        corr.correct()
    _untouched(scope)


def test_a_correction_beyond_the_rms_bound_is_refused_and_the_bounds_are_the_correctors():
    scope = CountingScope()
    scope.output[1:] = 4.0  # 4 rad a mode: 12.6 rad RMS over Z2..Z11
    corr = Corrector(scope, scope.predict, n_modes=J, uncertainty_threshold=None)
    with pytest.raises(ImplausibleCorrectionError, match=r"12\.6 rad RMS.*10 rad RMS"):
        corr.correct()
    _untouched(scope)
    corr.bounds = CorrectionBounds(max_rms_rad=20.0)  # a rig that needs more
    corr.correct()
    np.testing.assert_allclose(scope.exc[1:], -4.0)


def test_a_realistic_strong_correction_passes_the_default_gate():
    # 2.5 rad RMS, concentrated in two modes: what the project corrects, never refused
    c = np.zeros(28)
    c[3], c[10] = 2.0, -1.5
    from napari_reflao.slm import SLMLayout

    check_correction(c, c, layout=SLMLayout())
    assert DEFAULT_BOUNDS.max_mode_rad >= 3 * 2.5


def test_a_phase_step_the_slm_cannot_show_is_refused():
    from napari_reflao.slm import SLMGeometry, SLMLayout

    small = SLMGeometry(centre_x_px=480, centre_y_px=576, radius_px=8.0)
    layout = SLMLayout(exc=small, det=small)
    scope = CountingScope(layout=layout)
    scope.output[10] = 2.0  # 2 rad of spherical: within the mode bound ...
    step = max_phase_step_rad_per_px(np.r_[np.zeros(10), 2.0], 8.0)
    assert step > math.pi / 2  # ... but steeper than pi/2 a pixel on an 8 px pupil
    corr = Corrector(scope, scope.predict, n_modes=J, uncertainty_threshold=None)
    with pytest.raises(ImplausibleCorrectionError, match="between neighbouring SLM pixels"):
        corr.correct()
    _untouched(scope)
    # the steepest step of defocus is at the rim: 4 sqrt(3) rad per pupil radius per rad
    assert max_phase_step_rad_per_px([0, 0, 0, 1.0], 1.0) == pytest.approx(4 * math.sqrt(3))


def test_nan_sigmas_are_refused_when_the_uncertainty_gate_uses_them():
    scope = CountingScope()
    scope.output[3] = 0.5
    scope.sigma = np.full(J, np.nan)  # a variance head with a zero feature std
    corr = Corrector(scope, scope.predict, n_modes=J)  # the gate on (default)
    with pytest.raises(ImplausibleCorrectionError, match=r"sigmas of Z2-Z11.*variance head"):
        corr.correct()
    _untouched(scope)
    corr.uncertainty_threshold = None  # the gate off: the sigmas are not used
    corr.correct()
    assert scope.exc[3] == pytest.approx(-0.5)


def test_a_sensorless_probe_beyond_the_bounds_is_never_displayed():
    scope = CountingScope(two_photon="TwoPhoton")
    signal = TwoPhotonSignal(scope)
    probe = np.zeros(J)
    probe[4] = 50.0
    with pytest.raises(ImplausibleCorrectionError, match="Z5 is 50 rad"):
        signal(probe)
    _untouched(scope)
    assert scope.frames == 0


@pytest.mark.parametrize("bad", [{"max_mode_rad": 0}, {"max_rms_rad": math.nan},
                                 {"max_step_rad_per_px": 4.0}, {"max_mode_rad": True}])
def test_bounds_are_checked(bad):
    with pytest.raises(ValueError, match="CorrectionBounds"):
        CorrectionBounds(**bad)
    with pytest.raises(ValueError, match="CorrectionBounds"):
        Corrector(CountingScope(), CountingScope().predict, n_modes=J, bounds=SimpleNamespace())


# ------------------------------------------------------------------ class B: arguments first
@pytest.mark.parametrize("kwargs", [{"gain": 5.0}, {"gain": math.nan}, {"min_improvement": 2.0},
                                    {"z_offsets_um": [0.0, math.inf]}, {"z_offsets_um": []},
                                    {"max_iterations": 0}, {"max_iterations": 2.5}])
def test_closed_loop_arguments_are_refused_before_the_first_stack(kwargs):
    scope = CountingScope()
    corr = Corrector(scope, scope.predict, n_modes=J)
    signal_calls = []
    with pytest.raises(ValueError):
        corr.closed_loop(**{"max_iterations": 2, **kwargs},
                         signal=lambda: signal_calls.append(1) or 1.0)
    assert scope.snaps == 0 and not signal_calls
    _untouched(scope)


@pytest.fixture
def rig():
    from napari_reflao.acquisition import from_config

    scope = from_config(SIM_CFG, n_modes=15)
    core = scope.core
    core.setProperty("Bench", "StackSize_px", 64)
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Reflector", "Beads on mirror")
    core.setProperty("Bench", "AberrationModes", 15)
    core.setProperty("Bench", "AberrationSeed", 4)
    core.setProperty("Bench", "AberrationRMS_rad", 0.5)
    core.setProperty("SLM", "SettleTime_ms", 1.0)
    yield scope
    scope.close()


class TruthNetwork:
    """Reads the total aberration (sample and SLM) from the simulator's truth, both paths."""

    def __init__(self, scope):
        from napari_reflao.devices import bench_of
        from napari_reflao.truth import BenchTruth

        self.scope = scope
        self.truth = BenchTruth(bench_of(scope.core), n_modes=15)

    def __call__(self, stacks):
        a = self.truth.aberration_rad()
        return {"exc": np.tile(a + self.scope.exc_rad[:15], (len(stacks), 1)),
                "det": np.tile(a + self.scope.det_rad[:15], (len(stacks), 1))}


def _nothing_done(scope, before, exc):
    used = scope.counts - before
    assert (used.frames, used.slm_displays, used.stacks) == (0, 0, 0), used
    np.testing.assert_array_equal(scope.exc_rad, exc)


@pytest.mark.parametrize("kwargs", [
    {"rounds": 0}, {"rounds": 1.5}, {"bias_rad": -0.7}, {"search": "random"},
    {"search_modes": [2, 3]},  # no calibrated curvature for tip and tilt
    {"search_modes": [7, 7]}, {"network_modes": [0, 4]}, {"z_offsets_um": [math.nan]},
    {"max_frames": 15.5},
], ids=lambda k: "-".join(f"{a}={v}" for a, v in k.items()))
def test_hybrid_arguments_are_refused_before_the_first_frame(rig, kwargs):
    corr = Corrector(rig, TruthNetwork(rig), n_modes=15)
    before, exc = rig.counts, rig.exc_rad
    with pytest.raises(ValueError):
        hybrid_correct(corr, TwoPhotonSignal(rig), **kwargs)
    _nothing_done(rig, before, exc)


def test_the_hybrid_budget_is_its_real_minimum(rig):
    blind = (7, 8, 9, 10)  # the blind modes within Z2..Z15
    least = hybrid_min_frames(rig.n_planes, 1, len(blind))
    assert least == 1 + 3 + 3 + 1 + (len(blind) + 3)
    corr = Corrector(rig, TruthNetwork(rig), n_modes=15)
    before, exc = rig.counts, rig.exc_rad
    with pytest.raises(ValueError, match=f"at least {least}"):
        hybrid_correct(corr, TwoPhotonSignal(rig), max_frames=least - 1)
    _nothing_done(rig, before, exc)
    res = hybrid_correct(corr, TwoPhotonSignal(rig), max_frames=least)
    assert res.counts.frames <= least
    assert res.search.measurements >= len(blind) + 2  # a whole round was searched


@pytest.mark.parametrize("kwargs", [{"rounds": 0}, {"bias_rad": 0.0}, {"search_modes": [2]},
                                    {"max_frames": 25}, {"loop_iterations": True}],
                         ids=lambda k: "-".join(f"{a}={v}" for a, v in k.items()))
def test_loop_and_search_arguments_are_refused_before_the_first_frame(rig, kwargs):
    rig.core.setProperty("Bench", "Reflector", "Beads in agarose")
    corr = Corrector(rig, TruthNetwork(rig), mode="guide_star", n_modes=15)
    before, exc = rig.counts, rig.exc_rad
    with pytest.raises(ValueError):
        loop_and_search(corr, TwoPhotonSignal(rig), **kwargs)
    _nothing_done(rig, before, exc)


def test_the_minimum_frames_of_each_search_are_what_one_round_takes():
    assert search_min_frames("curvature", 10) == 13  # first, 10 probes, scale probe, accept
    assert search_min_frames("model", 10) == 12
    assert search_min_frames("modal", 10) == 23  # first, 20 probes, two accept frames
    assert loop_and_search_min_frames(3, 3, 18) == 1 + 10 + 21
    # the simulated rig's defaults (3 planes): the CLI's --max-frames bound is the least
    from napari_reflao.cli._correction import LEAST_HYBRID_FRAMES, SEARCH_CHOICES
    from napari_reflao.correction import SEARCHES

    assert LEAST_HYBRID_FRAMES == min(hybrid_min_frames(3, 1, 10, search=s) for s in SEARCHES)
    assert SEARCH_CHOICES == SEARCHES  # --search offers every search, and only those
    assert search_min_frames("diversity", 25) == 4  # whatever the modes it fits


# ------------------------------------------------------------------ matrix files (class C)
@pytest.mark.parametrize("text", [
    '{"matrix": ' + "[" * 50_000 + "]" * 50_000 + "}",  # RecursionError today
    '{"matrix": [[1, 0], [0, ' + "9" * 400 + "]]}",  # an integer too large for a float
    '{"matrix": [[1, 0], [0, true]]}',
    '{"matrix": [[1, 0, 0], [0, 1]]}',
    '{"kind": "napari-reflao SLM coefficients", "exc_rad": [0, 1], "matrix": [[1]]}',
    "[[1, 0], [0, 1]]",
], ids=["deep", "huge-int", "bool", "ragged", "coefficients", "bare-list"])
def test_bad_matrix_files_are_a_value_error_naming_the_file(tmp_path, text):
    p = tmp_path / "m.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"m\.json"):
        load_matrix(p)


def test_a_missing_matrix_file_is_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_matrix(tmp_path / "missing.json")


def test_the_hybrids_search_probes_follow_the_correctors_bounds(rig):
    from napari_reflao.correction import ImplausibleCorrectionError

    start = np.zeros(15)
    start[6] = 7.6  # Z7 within 8 rad: the search's probes (+/- 0.7 rad) go beyond it
    rig.display(start, None)
    corr = Corrector(rig, TruthNetwork(rig), n_modes=15)
    signal = TwoPhotonSignal(rig)
    with pytest.raises(ImplausibleCorrectionError, match=r"Z7 is 8\.3 rad"):
        hybrid_correct(corr, signal, final_shot=False, guard=False)
    corr.bounds = CorrectionBounds(max_mode_rad=12.0)  # a rig that allows more: its probes too
    rig.display(start, None)
    res = hybrid_correct(corr, signal, final_shot=False, guard=False)
    assert res.search.measurements > 0
    assert signal.bounds is DEFAULT_BOUNDS  # the signal's own bounds again afterwards
