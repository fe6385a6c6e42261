"""Hybrid correction: the network for the modes a mirror shows, two-photon frames for the rest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_reflao.acquisition import from_config
from napari_reflao.correction import (
    BLIND_MODES,
    DEFAULT_CURVATURE,
    GUIDE_STAR_SEARCH_MODES,
    Corrector,
    TwoPhotonSignal,
    apply_visible,
    blind_modes,
    curvature_span,
    hybrid_correct,
    loop_and_search,
    rig_curvature,
    visible_modes,
)
from napari_reflao.devices import bench_of
from napari_reflao.optics import RigProfile, parity_vector
from napari_reflao.truth import BenchTruth

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
J = 15
ODD = np.array([j for j in range(2, J + 1) if parity_vector(J)[j - 1] < 0])


@pytest.fixture
def scope():
    scope = from_config(SIM_CFG, n_modes=J)
    core = scope.core
    core.setProperty("Bench", "StackSize_px", 64)  # small optics: fast tests
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Reflector", "Beads on mirror")
    core.setProperty("Bench", "AberrationModes", J)
    core.setProperty("Bench", "AberrationSpectrum", "Smooth")
    core.setProperty("Bench", "AberrationSeed", 4)
    core.setProperty("Bench", "AberrationRMS_rad", 1.0)  # a pupil-plane layer: exact truth
    core.setProperty("SLM", "SettleTime_ms", 1.0)
    yield scope
    scope.close()


class MirrorNetwork:
    """A 'mirror network' as a stack allows: the even modes right, the odd ones noise.

    It reads the total aberration the light meets (the sample's plus what the SLM shows), as a
    trained network does, from the simulator's truth; ``even_gain`` scales its even estimate
    (1: right, negative: a network that makes things worse).
    """

    def __init__(self, scope, even_gain: float = 1.0) -> None:
        self.scope = scope
        self.truth = BenchTruth(bench_of(scope.core), n_modes=J)
        self.even_gain = even_gain
        self.rng = np.random.default_rng(0)
        self.odd_guesses: list[np.ndarray] = []

    def __call__(self, stacks: np.ndarray) -> dict[str, np.ndarray]:
        total = self.truth.aberration_rad() + self.scope.exc_rad[:J]
        est = np.where(parity_vector(J) > 0, self.even_gain * total, 0.0)
        guess = self.rng.normal(scale=0.8, size=J)  # what a mirror cannot show: noise
        est[ODD - 1] = guess[ODD - 1]
        self.odd_guesses.append(guess[ODD - 1])
        det = self.truth.aberration_rad() + self.scope.det_rad[:J]
        return {"exc": np.tile(est, (len(stacks), 1)), "det": np.tile(det, (len(stacks), 1))}


def test_visible_and_blind_modes_follow_the_parity_of_the_mirror() -> None:
    assert visible_modes("mirror", 15) == (4, 5, 6, 11, 12, 13, 14, 15)
    assert visible_modes("guide_star", 6) == (2, 3, 4, 5, 6)
    assert blind_modes(28) == BLIND_MODES == (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    with pytest.raises(ValueError, match="mode"):
        visible_modes("transmission")


def test_mirror_mode_applies_only_what_a_stack_sees_and_names_the_rest(scope) -> None:
    net = MirrorNetwork(scope)
    corr = Corrector(scope, net, n_modes=J)
    est = corr.estimate(corr.acquire())
    correction, left = apply_visible(corr, est)
    assert left == (2, 3, 7, 8, 9, 10)
    np.testing.assert_array_equal(correction[ODD - 1], 0.0)  # the odd guess was not applied
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    even = np.flatnonzero(parity_vector(J) > 0)[1:]
    np.testing.assert_allclose(correction[even], -truth.aberration_rad()[even], atol=1e-12)


def test_the_hybrid_reaches_the_diffraction_limit_that_the_odd_guess_would_spoil(scope) -> None:
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    before = truth(None).two_photon
    net = MirrorNetwork(scope)
    corr = Corrector(scope, net, n_modes=J)
    res = hybrid_correct(corr, TwoPhotonSignal(scope))
    after = truth(res.correction_rad).two_photon
    assert before < 0.4 and after > 0.93, (before, after)
    # applying the network's odd guess would have been far worse than the search
    with_guess = res.correction_rad.copy()
    with_guess[ODD - 1] -= net.odd_guesses[0]
    assert truth(with_guess).two_photon < after - 0.2
    assert res.search_modes == (7, 8, 9, 10) and res.network_modes == visible_modes("mirror", J)
    # every frame counted by the microscope: two stacks, the search, two guard frames
    c = res.counts
    assert (c.stacks, c.camera_frames) == (2, 6)
    assert c.two_photon_frames == res.search.measurements + 2
    assert c.frames <= 45
    assert res.rig_time_s == pytest.approx(c.rig_time_s(scope.timing))
    assert res.rig_time_s >= c.two_photon_frames * 0.1  # 100 ms frames
    d = res.to_dict()
    assert d["frames"] == c.frames and d["two_photon_frames"] == c.two_photon_frames


def test_the_search_steps_with_the_curvature_the_rig_profile_measured(scope, monkeypatch):
    """A rig's measured two-photon curvature replaces the typical one, mode by mode."""
    import napari_reflao.correction._hybrid_search as hybrid  # where the search runs

    corr = Corrector(scope, MirrorNetwork(scope), n_modes=J)
    assert rig_curvature(corr) == DEFAULT_CURVATURE  # no rig: the simulator's typical values
    corr.rig = RigProfile.typical().with_two_photon_curvature(  # what from_model(rig=) sets
        (7, 8), [0.9, 1.1], bias_rad=0.7, frames=5)
    seen = []
    real = hybrid.curvature_sensorless

    def spy(measure, k, *args, **kwargs):
        seen.append(np.array(k, dtype=float))
        return real(measure, k, *args, **kwargs)

    monkeypatch.setattr(hybrid, "curvature_sensorless", spy)
    hybrid_correct(corr, TwoPhotonSignal(scope))
    assert seen[0][6] == 0.9 and seen[0][7] == 1.1  # measured
    assert seen[0][8] == DEFAULT_CURVATURE[9]  # not measured: typical
    seen.clear()
    hybrid_correct(corr, TwoPhotonSignal(scope), curvature=dict.fromkeys(range(4, J + 1), 2.0))
    assert seen[0][6] == 2.0  # one passed explicitly wins
    # what a report says of it: the range against the typical values, over the modes both know
    assert curvature_span({7: 0.5 * DEFAULT_CURVATURE[7], 9: 1.2 * DEFAULT_CURVATURE[9],
                           99: 5.0}) == pytest.approx((0.5, 1.2))
    assert curvature_span({99: 1.0}) is None


def test_the_guard_never_leaves_the_focus_worse_than_it_found_it(scope) -> None:
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    start = np.zeros(J)
    start[4] = 0.3
    scope.display(start, None)
    before = truth(start).two_photon
    corr = Corrector(scope, MirrorNetwork(scope, even_gain=-1.0), n_modes=J)  # doubles it
    res = hybrid_correct(corr, TwoPhotonSignal(scope), final_shot=True)
    assert truth(res.correction_rad).two_photon >= before - 0.01


def test_the_budget_is_a_promise(scope) -> None:
    corr = Corrector(scope, MirrorNetwork(scope), n_modes=J)
    res = hybrid_correct(corr, TwoPhotonSignal(scope), max_frames=24)
    assert res.counts.frames <= 24
    with pytest.raises(ValueError, match="at least 15"):  # 1 + 3 + 3 + 1 + (4 + 3)
        hybrid_correct(corr, TwoPhotonSignal(scope), max_frames=12)


@pytest.mark.parametrize("search", ["modal", "model"])
def test_the_other_searches_run_in_the_hybrid_too(scope, search) -> None:
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    before = truth(None).two_photon
    corr = Corrector(scope, MirrorNetwork(scope), n_modes=J)
    res = hybrid_correct(corr, TwoPhotonSignal(scope), search=search, final_shot=False)
    assert truth(res.correction_rad).two_photon > before + 0.3
    assert res.counts.frames <= 45


class BiasedGuideNetwork:
    """A guide-star network whose precision ends somewhere: the truth plus a fixed error.

    It reads the detection path's total aberration (the sample's plus what the detection half
    shows) from the simulator's truth and adds ``error_rad`` to every estimate -- the part a
    network's repeated estimates cannot remove, so a loop of them stops short by ``error_rad``.
    """

    def __init__(self, scope, error_rad: np.ndarray, gain: float = 1.0) -> None:
        self.scope = scope
        self.truth = BenchTruth(bench_of(scope.core), n_modes=J)
        self.error = np.asarray(error_rad, dtype=float)
        self.gain = gain

    def __call__(self, stacks: np.ndarray) -> dict[str, np.ndarray]:
        det = self.gain * (self.truth.aberration_rad() + self.scope.det_rad[:J]) + self.error
        return {"det": np.tile(det, (len(stacks), 1))}


def _guide_scope(scope):
    scope.core.setProperty("Bench", "Reflector", "Beads in agarose")
    return scope


ERROR = np.zeros(J)
ERROR[[4, 6, 10, 11]] = [0.35, -0.3, 0.3, -0.25]  # Z5, Z7, Z11, Z12


def test_the_search_takes_the_loop_past_the_networks_precision(scope) -> None:
    scope = _guide_scope(scope)
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    before = truth(None).two_photon
    corr = Corrector(scope, BiasedGuideNetwork(scope, ERROR), mode="guide_star", n_modes=J)
    res = loop_and_search(corr, TwoPhotonSignal(scope), loop_iterations=2)
    assert res.loop is not None
    after_loop = truth(res.loop.correction_rad).two_photon
    after = truth(res.correction_rad).two_photon
    # the loop stops where the network's error leaves it; the search takes the rest
    assert before < 0.5 and after_loop < 0.85 and after > 0.95, (before, after_loop, after)
    assert res.search_modes == tuple(range(4, J + 1))  # GUIDE_STAR_SEARCH_MODES within Z4..ZJ
    assert GUIDE_STAR_SEARCH_MODES == tuple(range(4, 22))
    # every frame counted by the microscope: the loop's stacks and checks, the search's frames
    c = res.counts
    assert c.stacks == 3 * res.loop.iterations and c.camera_frames == 3 * c.stacks
    assert c.two_photon_frames == res.loop.signal_measurements + res.search.measurements
    d = res.to_dict()
    assert d["loop"]["updates_kept"] == res.loop.iterations
    assert d["frames"] == c.frames


def test_loop_and_search_never_leaves_the_focus_worse(scope) -> None:
    scope = _guide_scope(scope)
    truth = BenchTruth(bench_of(scope.core), n_modes=J)
    before = truth(None).two_photon
    corr = Corrector(scope, BiasedGuideNetwork(scope, ERROR, gain=-1.0), mode="guide_star",
                     n_modes=J)  # a network that doubles the aberration
    res = loop_and_search(corr, TwoPhotonSignal(scope), loop_iterations=2)
    assert res.loop is not None and res.loop.iterations == 0 and res.loop.stopped_by == "signal"
    assert truth(res.correction_rad).two_photon >= before - 0.01


def test_loop_and_search_keeps_to_its_budget_and_says_what_it_needs(scope) -> None:
    scope = _guide_scope(scope)
    corr = Corrector(scope, BiasedGuideNetwork(scope, ERROR), mode="guide_star", n_modes=J)
    res = loop_and_search(corr, TwoPhotonSignal(scope), loop_iterations=3, max_frames=40)
    assert res.counts.frames <= 40
    assert res.loop is not None and res.loop.iterations <= 2  # the search keeps its share
    with pytest.raises(ValueError, match="at least 26"):  # 1 + 10 + (12 + 3)
        loop_and_search(corr, TwoPhotonSignal(scope), max_frames=20)
    with pytest.raises(ValueError, match="loop_iterations"):
        loop_and_search(corr, TwoPhotonSignal(scope), loop_iterations=0)
    with pytest.raises(ValueError, match="search_modes"):
        loop_and_search(corr, TwoPhotonSignal(scope), search_modes=[])


def test_loop_and_search_refuses_an_early_stop_it_cannot_apply_before_any_frame(scope) -> None:
    scope = _guide_scope(scope)
    corr = Corrector(scope, BiasedGuideNetwork(scope, ERROR), mode="guide_star", n_modes=J)
    before = scope.counts
    with pytest.raises(ValueError, match="min_gain stops the curvature search"):
        loop_and_search(corr, TwoPhotonSignal(scope), search="modal", min_gain=0.02)
    with pytest.raises(ValueError, match="fraction >= 0"):
        loop_and_search(corr, TwoPhotonSignal(scope), min_gain=-1.0)
    assert (scope.counts - before).frames == 0
    # six rounds allowed: the early stop ends the search once a round no longer gains 2 %
    res = loop_and_search(corr, TwoPhotonSignal(scope), loop_iterations=1, rounds=6,
                          min_gain=0.02)
    n = len(res.search_modes)
    assert res.search.measurements < 1 + 6 * (n + 2)
    gains = np.diff(res.search.metric_history) / np.array(res.search.metric_history[:-1])
    assert gains[-1] < 0.02 and np.all(gains[:-1] >= 0.02)
