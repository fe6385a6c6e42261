"""Two-photon phase diversity: the excitation phase read from the bead images (issue 25).

Physical facts first: a two-photon frame of point beads is the bead map convolved with
``I_exc^2``; one frame cannot tell ``phi(rho)`` from ``-phi(-rho)`` (the even modes' sign), a
frame with a known defocus added can; the odd modes a mirror hides are in the images. Then the
search on the simulated microscope: it raises the true two-photon signal, never ends below its
start, and counts every frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_reflao.correction import (
    DiversityFitter,
    TwoPhotonSignal,
    diversity_fitter_for,
    diversity_search,
)
from napari_reflao.optics import ForwardModel, Imperfections, Sample
from napari_reflao.optics.metrics import _ideal_two_photon_sum
from napari_reflao.optics.scanning import BeadField, scanned_two_photon_image

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
FRAME = (128, 128)  # a 64 px pupil: 2N x 2N pixels at lambda / 4 NA


def _aberration(seed: int, rms: float, modes: tuple[int, ...]) -> np.ndarray:
    gen = np.random.default_rng(seed)
    a = np.zeros(28)
    v = gen.normal(size=len(modes))
    a[[j - 1 for j in modes]] = v * rms / np.sqrt(np.sum(v**2))
    return a


@pytest.fixture(scope="module")
def fitter() -> DiversityFitter:
    return diversity_fitter_for(None, 28, FRAME, max_iterations=200)


def _frames(fitter: DiversityFitter, aberration: np.ndarray, patterns: list[np.ndarray],
            photons_per_bead: float | None = None, seed: int = 0) -> np.ndarray:
    """Frames of 30 beads under ``aberration`` (pupil, radians) with ``patterns`` on the SLM."""
    m = fitter.model
    ref = ForwardModel(m.params, m.imperfections, 28, precision="double")
    beads = BeadField(count=30, seed=11, margin_um=6.0).map(m.params)
    out = []
    for p in patterns:
        e = np.asarray(ref.excitation_field(p, Sample(reflector="mirror", exc_rad=aberration)))[0]
        img = scanned_two_photon_image(np.abs(e) ** 2, beads) / _ideal_two_photon_sum(m.params)
        out.append(img)
    frames = np.array(out)
    if photons_per_bead is not None:
        frames = np.random.default_rng(seed).poisson(frames * photons_per_bead).astype(float)
    return frames


def _defocus(rad: float) -> np.ndarray:
    p = np.zeros(28)
    p[3] = rad
    return p


def test_differentiable_excitation_intensity_is_the_forward_models(fitter):
    m = fitter.model
    ref = ForwardModel(m.params, m.imperfections, 28, precision="double")
    a = _aberration(1, 0.6, tuple(range(4, 16)))
    slm = _aberration(2, 0.3, tuple(range(2, 12)))
    want = np.abs(np.asarray(ref.excitation_field(slm, Sample(exc_rad=a))))[0] ** 2
    got = m.excitation_intensity(Sample(), exc_slm_rad=slm, exc_rad=a).detach().numpy()[0]
    np.testing.assert_allclose(got, want, atol=2e-6 * want.max())


def test_one_frame_cannot_tell_the_sign_of_the_even_modes_and_a_defocused_one_can(fitter):
    # |F{A exp(i phi(rho))}|^2 = |F{A exp(-i phi(-rho))}|^2: flip the even modes, keep the odd
    a = _aberration(3, 0.5, (5, 6, 7, 8, 9, 10, 11, 12))
    twin = a.copy()
    even = [4, 5, 10, 11]  # Z5, Z6, Z11, Z12 (0-based indices)
    twin[even] = -twin[even]
    fitter_i = DiversityFitter(fitter.model.params, Imperfections.none(), 28, gamma=1e-6)
    one = _frames(fitter_i, a, [np.zeros(28)])
    c_true = fitter_i.fit(one, np.zeros((1, 28)), start_rad=a, modes=(4,)).start_cost
    c_twin = fitter_i.fit(one, np.zeros((1, 28)), start_rad=twin, modes=(4,)).start_cost
    assert c_true == pytest.approx(c_twin, abs=1e-9)
    pats = [np.zeros(28), _defocus(1.0), _defocus(-1.0)]
    three = _frames(fitter_i, a, pats)
    c_true = fitter_i.fit(three, np.array(pats), start_rad=a, modes=(4,)).start_cost
    c_twin = fitter_i.fit(three, np.array(pats), start_rad=twin, modes=(4,)).start_cost
    assert c_true < 1e-4 and c_twin > 100 * c_true, (c_true, c_twin)


def test_the_fit_finds_coma_and_trefoil_a_mirror_cannot_see_and_their_sign(fitter):
    a = _aberration(4, 0.5, (7, 8, 9, 10))  # odd modes only: invisible to a mirror's stack
    pats = [np.zeros(28), _defocus(1.0), _defocus(-1.0)]
    # 30 beads of 20000 photons (bright beads, or frames averaged); at 2000 photons the fit
    # reads trefoil to ~0.09 rad, the shot-noise limit of so few photons
    frames = _frames(fitter, a, pats, photons_per_bead=20000.0)
    fit = fitter.fit(frames, np.array(pats))  # from zero
    err = fit.exc_rad[3:] - a[3:]
    assert np.max(np.abs(err[3:7])) < 0.03  # Z7..Z10, sign and size, to a few hundredths
    assert np.sqrt(np.sum(err**2)) < 0.05
    assert fit.cost < fit.start_cost


def test_bad_frames_are_refused_with_what_to_do(fitter):
    with pytest.raises(ValueError, match="lambda / 4 NA"):
        fitter.fit(np.zeros((2, 100, 100)), np.zeros((2, 28)))
    with pytest.raises(ValueError, match="2 frames but 3 SLM patterns"):
        fitter.fit(np.ones((2, *FRAME)), np.zeros((3, 28)))
    with pytest.raises(ValueError, match="no light"):
        fitter.fit(np.zeros((2, *FRAME)), np.zeros((2, 28)))
    with pytest.raises(ValueError, match="square frame"):
        diversity_fitter_for(None, 28, (128, 96))


# ---------------------------------------------------------------------- on the simulated rig
@pytest.fixture
def beads_in_agarose():
    from napari_reflao.acquisition import from_config
    from napari_reflao.devices import bench_of
    from napari_reflao.truth import BenchTruth

    mic = from_config(SIM_CFG)
    core, bench = mic.core, mic.bench
    core.setProperty(bench, "Reflector", "Beads in agarose")
    core.setProperty(bench, "AberrationRMS_rad", 0.0)
    core.setProperty(bench, "MirrorZ_um", 0.0)
    yield mic, BenchTruth(bench_of(core))
    mic.close()


def _put(mic, spectrum: str, rms: float, seed: int) -> None:
    core, bench = mic.core, mic.bench
    core.setProperty(bench, "AberrationSpectrum", spectrum)
    core.setProperty(bench, "AberrationParity", "All")
    core.setProperty(bench, "LayerDistance_um", 0.0)
    core.setProperty(bench, "AberrationSeed", seed)
    core.setProperty(bench, "AberrationRMS_rad", rms)


def test_the_search_corrects_from_the_bead_images_and_counts_every_frame(beads_in_agarose):
    mic, truth = beads_in_agarose
    _put(mic, "Tissue", 0.8, 9901)
    start = truth(None).two_photon
    assert start < 0.6
    signal = TwoPhotonSignal(mic)
    fitter = diversity_fitter_for(None, 28, mic.snap_two_photon().shape)
    before = mic.counts
    res = diversity_search(signal, fitter, np.zeros(28), max_measurements=12)
    used = mic.counts - before
    assert used.two_photon_frames == res.measurements <= 12
    np.testing.assert_allclose(mic.exc_rad[:28], res.correction_rad[:28])
    after = truth(mic.exc_rad).two_photon
    assert after > 0.9 > start
    assert res.metric_history == sorted(res.metric_history)  # the best measured, kept
    assert len(res.fits) >= 1 and all(f.cost <= f.start_cost for f in res.fits)


def test_the_search_refuses_bad_arguments_before_the_first_frame(beads_in_agarose):
    mic, _ = beads_in_agarose
    fitter = diversity_fitter_for(None, 28, mic.snap_two_photon().shape)
    signal = TwoPhotonSignal(mic)
    for kwargs, match in (({"max_measurements": 3}, "at least 4"),
                          ({"max_measurements": 8, "diversity_rad": 0.0}, "diversity_rad"),
                          ({"max_measurements": 8, "fit_frames": 2}, "fit_frames"),
                          ({"max_measurements": 8, "patience": 0}, "patience")):
        before = mic.counts
        with pytest.raises(ValueError, match=match):
            diversity_search(signal, fitter, np.zeros(28), **kwargs)
        assert (mic.counts - before).frames == 0


def test_the_hybrid_runs_the_diversity_search_within_its_budget(beads_in_agarose):
    from napari_reflao.correction import Corrector, hybrid_correct

    mic, truth = beads_in_agarose
    core, bench = mic.core, mic.bench
    core.setProperty(bench, "Reflector", "Beads on mirror")
    _put(mic, "Recipe", 0.7, 9902)
    start = truth(None).two_photon
    mirror = Corrector.from_model(mic, "network2", mode="mirror")
    out = hybrid_correct(mirror, TwoPhotonSignal(mic), search="diversity", max_frames=14)
    assert out.counts.frames <= 14
    assert out.search.measurements >= 4 and out.search_modes == tuple(range(4, 29))
    assert truth(mic.exc_rad).two_photon > start
    # one curvature round of the blind modes first, then the fit: refused below its least
    mic.display(None, None)
    with pytest.raises(ValueError, match="give at least 25"):
        hybrid_correct(mirror, TwoPhotonSignal(mic), search="curvature+diversity",
                       max_frames=24)
    out = hybrid_correct(mirror, TwoPhotonSignal(mic), search="curvature+diversity",
                         max_frames=26)
    assert out.counts.frames <= 26 and out.search_modes == (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    assert out.search.measurements >= 13 + 4  # the curvature round and one diversity round
    assert truth(mic.exc_rad).two_photon > start


class _Gaussian:
    """A two-photon signal ``exp(-sum_j k_j (c_j - c*_j)^2)`` with the TwoPhotonSignal API."""

    def __init__(self, optimum: np.ndarray, k: np.ndarray) -> None:
        self.optimum, self.k = optimum, k
        self.dark_counts_per_px = 0.0
        self.frames = 0
        self.shown = np.zeros_like(optimum)

    def __call__(self, rec: np.ndarray) -> float:
        return self.frame(rec)[1]

    def frame(self, rec: np.ndarray) -> tuple[np.ndarray, float]:
        self.frames += 1
        self.shown = np.asarray(rec, dtype=float)[: self.optimum.size].copy()
        v = float(np.exp(-np.sum(self.k * (self.shown - self.optimum) ** 2)))
        return np.full(FRAME, v), v

    def display_record(self, rec: np.ndarray) -> None:
        self.shown = np.asarray(rec, dtype=float)[: self.optimum.size].copy()


class _MissingFitter:
    """A fit whose every proposed move is 1 rad of Z7 the wrong way (the signal falls)."""

    n_modes = 28

    def fit(self, frames, exc_slm_rad, *, start_rad, dark_counts_per_px, modes):
        from napari_reflao.correction import DiversityFit

        a = np.asarray(start_rad, dtype=float).copy()
        a[6] += 1.0
        return DiversityFit(exc_rad=a, start_rad=start_rad, fitted_modes=(7,), cost=0.0,
                            start_cost=0.0, iterations=1, frames=len(frames))


def test_curvature_then_diversity_gives_the_frames_it_left_to_the_curvature_search():
    """The fit stops after two refused moves; the frames left go on in the curvature search."""
    from types import SimpleNamespace

    from napari_reflao.correction._hybrid_search import DEFAULT_CURVATURE, _search

    optimum = np.zeros(28)
    blind = (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    optimum[[j - 1 for j in blind]] = np.linspace(-0.5, 0.5, len(blind))
    k = np.zeros(28)  # the curvature the search assumes: the Gaussian's own
    for j, v in DEFAULT_CURVATURE.items():
        k[j - 1] = v
    signal = _Gaussian(optimum, k)
    fake = SimpleNamespace(microscope=SimpleNamespace(), slm_maps={"exc": np.eye(28)},
                           diversity_fitter=lambda shape: _MissingFitter())
    res = _search(signal, "curvature+diversity", np.zeros(28), blind,
                  curvature=DEFAULT_CURVATURE, bias_rad=0.7, rounds=3, cap=45, corrector=fake)
    assert res.measurements == signal.frames <= 45
    # one curvature round (N + 3 = 13), the fit's 3 + 2 refused moves (5), then the search
    assert res.measurements > 13 + 5 + len(blind)
    assert res.metric_history == sorted(res.metric_history)
    start = float(np.exp(-np.sum(k * optimum**2)))
    assert res.metric > start and res.metric > 0.99
    np.testing.assert_allclose(res.correction_rad[:28], optimum, atol=0.06)


class _Recording(_Gaussian):
    """The Gaussian signal, keeping ``(frame, record)`` while ``recorded`` is a list."""

    recorded = None

    def __call__(self, rec: np.ndarray) -> float:
        frame, value = self.frame(rec)
        if self.recorded is not None:
            self.recorded.append((frame, np.asarray(rec, dtype=float).copy()))
        return value


class _Spy:
    """A fitter that proposes no move and keeps what each fit was given."""

    n_modes = 28

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def fit(self, frames, exc_slm_rad, *, start_rad, dark_counts_per_px, modes):
        from napari_reflao.correction import DiversityFit

        self.calls.append((np.asarray(frames), np.asarray(exc_slm_rad)))
        a = np.asarray(start_rad, dtype=float).copy()
        return DiversityFit(exc_rad=a, start_rad=a, fitted_modes=(7,), cost=0.0,
                            start_cost=0.0, iterations=1, frames=len(frames))


def test_every_fit_reads_the_prior_frames_which_cost_no_frame():
    signal = _Gaussian(np.zeros(28), np.full(28, 0.5))
    prior = []
    for j in (7, 8):
        p = np.zeros(28)
        p[j - 1] = 0.7
        prior.append((np.full(FRAME, 0.1 * j), p))
    spy = _Spy()
    res = diversity_search(signal, lambda shape: spy, np.zeros(28), max_measurements=8,
                           prior_frames=prior, to_slm=np.eye(28))
    assert res.measurements == signal.frames  # the prior frames are not counted
    assert len(spy.calls) == 3
    for frames, patterns in spy.calls:
        np.testing.assert_array_equal(frames[0], prior[0][0])  # first, in order
        np.testing.assert_array_equal(frames[1], prior[1][0])
        np.testing.assert_array_equal(patterns[:2], [prior[0][1], prior[1][1]])
    assert [len(f) for f, _ in spy.calls] == [2 + 3, 2 + 5, 2 + 7]  # beside its own frames
    before = signal.frames
    with pytest.raises(ValueError, match="prior_frames must be frames of this detector"):
        diversity_search(signal, lambda shape: spy, np.zeros(28), max_measurements=8,
                         prior_frames=[(np.zeros((64, 64)), np.zeros(28))], to_slm=np.eye(28))
    assert signal.frames == before + 1  # refused after the start's frame, nothing displayed


def test_curvature_then_diversity_fits_the_curvature_round_s_probes():
    from types import SimpleNamespace

    from napari_reflao.correction._hybrid_search import DEFAULT_CURVATURE, _search

    blind = (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    k = np.zeros(28)
    for j, v in DEFAULT_CURVATURE.items():
        k[j - 1] = v
    signal = _Recording(np.zeros(28), k)
    spy = _Spy()
    fake = SimpleNamespace(microscope=SimpleNamespace(), slm_maps={"exc": np.eye(28)},
                           diversity_fitter=lambda shape: spy)
    res = _search(signal, "curvature+diversity", np.zeros(28), blind,
                  curvature=DEFAULT_CURVATURE, bias_rad=0.7, rounds=3, cap=45, corrector=fake)
    assert res.measurements == signal.frames <= 45
    assert signal.recorded is None  # the recording ended with the round
    frames, patterns = spy.calls[0]
    probes = len(frames) - 3  # the fit's own first round: centre and two diversities
    # the round's centre, a probe a mode, one more on the mode that moved most, the accept
    assert probes == len(blind) + 3
    biased = [int(np.flatnonzero(np.abs(p) > 0.5)[0]) + 1 for p in patterns[1:probes - 1]]
    assert set(biased) == set(blind) and len(biased) == len(blind) + 1


def test_auto_fits_the_bead_images_on_a_mirror_where_the_budget_holds_it():
    from napari_reflao.correction import MIRROR_SEARCH, auto_search, hybrid_min_frames

    assert MIRROR_SEARCH == "curvature+diversity"
    assert auto_search("mirror", 45, 3, 1, 10) == MIRROR_SEARCH
    assert auto_search("mirror", None, 3, 1, 10) == MIRROR_SEARCH
    least = hybrid_min_frames(3, 1, 10, search=MIRROR_SEARCH)
    assert auto_search("mirror", least, 3, 1, 10) == MIRROR_SEARCH
    assert auto_search("mirror", least - 1, 3, 1, 10) == "curvature"  # the fit would not fit
    assert auto_search("guide_star", 45, 3, 3, 18) == "curvature"


def test_auto_gives_the_fit_s_frames_to_the_curvature_search_where_frames_cannot_be_fitted():
    """A detector whose frames are off the model's grid: no fit, the curvature search goes on."""
    from types import SimpleNamespace

    from napari_reflao.correction._hybrid_search import DEFAULT_CURVATURE, _search

    k = np.zeros(28)
    for j, v in DEFAULT_CURVATURE.items():
        k[j - 1] = v
    optimum = np.zeros(28)
    blind = (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
    optimum[[j - 1 for j in blind]] = np.linspace(0.4, -0.4, len(blind))

    def unfittable(shape):
        raise ValueError("a two-photon frame of 100 x 60 pixels cannot be fitted")

    fake = SimpleNamespace(microscope=SimpleNamespace(), slm_maps={"exc": np.eye(28)},
                           diversity_fitter=unfittable)
    signal = _Gaussian(optimum, k)
    res = _search(signal, "curvature+diversity", np.zeros(28), blind,
                  curvature=DEFAULT_CURVATURE, bias_rad=0.7, rounds=3, cap=45, corrector=fake,
                  fallback=True)
    assert "cannot be fitted" in res.note and "curvature search took" in res.note
    assert res.measurements == signal.frames <= 45
    assert res.measurements > 13 + 1 + len(blind)  # the round, the fit's one frame, the search
    assert res.metric > 0.99
    # asked for by name (not auto), the same detector is refused with the fitter's message
    with pytest.raises(ValueError, match="cannot be fitted"):
        _search(_Gaussian(optimum, k), "curvature+diversity", np.zeros(28), blind,
                curvature=DEFAULT_CURVATURE, bias_rad=0.7, rounds=3, cap=45, corrector=fake)
