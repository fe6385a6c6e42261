"""The sensorless metric comes from the two-photon detector's frames, counted by the microscope."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_reflao.acquisition import from_config
from napari_reflao.correction import DarkFrameError, TwoPhotonSignal, frame_metric
from napari_reflao.devices import bench_of
from napari_reflao.truth import BenchTruth

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
J = 15


@pytest.fixture
def scope():
    scope = from_config(SIM_CFG, n_modes=J)
    core = scope.core
    core.setProperty("Bench", "StackSize_px", 64)  # small optics: fast tests
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Reflector", "Beads on mirror")
    core.setProperty("Bench", "AberrationModes", J)
    core.setProperty("SLM", "SettleTime_ms", 1.0)
    yield scope
    scope.close()


def test_the_metric_is_the_frames_mean_above_the_dark_level() -> None:
    frame = np.full((4, 8), 3, dtype=np.uint16)
    frame[0, 0] = 35
    assert frame_metric(frame) == pytest.approx(4.0)
    assert frame_metric(frame, 1.0) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="2-D"):
        frame_metric(np.zeros(5))


def test_the_metric_is_proportional_to_the_true_two_photon_signal(scope) -> None:
    core = scope.core
    core.setProperty("Bench", "Noise", "Off")
    core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 1000.0)
    core.setProperty("Bench", "AberrationSpectrum", "Smooth")
    core.setProperty("Bench", "AberrationRMS_rad", 1.0)
    truth = BenchTruth(bench_of(core), n_modes=J)
    signal = TwoPhotonSignal(scope)
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(4):
        exc = np.zeros(J)
        exc[1:] = rng.normal(scale=0.4, size=J - 1)
        ratios.append(signal(exc) / truth(exc).two_photon)
    np.testing.assert_allclose(ratios, ratios[0], rtol=3e-3)
    # counts per pixel of one diffraction-limited bead x beads: the scale of the ratio
    pixels = 128 * 128
    assert ratios[0] == pytest.approx(40 * 1000 * 100 / pixels, rel=3e-3)


def test_each_measurement_displays_the_excitation_keeps_detection_and_counts_frames(scope) -> None:
    det = np.zeros(J)
    det[4] = 0.5
    scope.display(None, det)
    signal = TwoPhotonSignal(scope, frames_per_measurement=2)
    before = scope.counts
    exc = np.zeros(J)
    exc[6] = 0.3
    signal(exc)
    signal(np.zeros(J))
    np.testing.assert_array_equal(scope.det_rad, det)
    used = scope.counts - before
    assert (used.two_photon_frames, used.slm_displays, used.camera_frames) == (4, 2, 0)
    assert signal.measurements == 2 and len(signal.history) == 2


def test_frames_are_kept_for_a_later_fit_only_while_asked(scope) -> None:
    scope.core.setProperty("Bench", "Noise", "Off")
    signal = TwoPhotonSignal(scope, frames_per_measurement=2)
    exc = np.zeros(J)
    exc[6] = 0.3
    value = signal(exc)
    assert signal.recorded is None  # by default nothing is kept
    signal.recorded = []
    assert signal(exc) == pytest.approx(value)
    frame, _ = signal.frame(np.zeros(J))
    assert len(signal.recorded) == 2 and signal.measurements == 3
    kept, shown = signal.recorded[0]
    np.testing.assert_array_equal(shown, exc)  # the record displayed
    assert kept.dtype == np.float64 and kept.shape == frame.shape
    assert frame_metric(kept) == pytest.approx(value)  # the mean of the two frames
    np.testing.assert_array_equal(signal.recorded[1][0], frame)
    signal.recorded = None
    signal(exc)
    assert signal.measurements == 4


def test_a_sample_that_does_not_fluoresce_is_refused_in_words(scope) -> None:
    scope.core.setProperty("Bench", "Reflector", "Mirror")
    with pytest.raises(DarkFrameError, match=r"dark .*Beads on mirror"):
        TwoPhotonSignal(scope)(np.zeros(J))


def test_without_a_detector_there_is_no_signal(scope) -> None:
    from napari_reflao.acquisition import Microscope

    with pytest.raises(ValueError, match="no two-photon detector"):
        TwoPhotonSignal(Microscope(scope.core, two_photon=False))


def test_the_dark_level_comes_from_the_detector(scope) -> None:
    core = scope.core
    core.setProperty("Bench", "Noise", "Off")
    signal = TwoPhotonSignal(scope)
    clean = signal(np.zeros(J))
    core.setProperty("TwoPhoton", "DarkCounts_per_px", 4.0)
    dark = TwoPhotonSignal(scope)
    assert dark.dark_counts_per_px == 4.0
    assert dark(np.zeros(J)) == pytest.approx(clean, abs=0.02)
