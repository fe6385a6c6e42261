"""The simulated two-photon detector: a physical two-photon frame of the beads, as a camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pymmcore_plus import DeviceInitializationState
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.devices import TWO_PHOTON_ROLE, bench_of
from napari_reflao.optics import excitation_strehl, two_photon_signal
from napari_reflao.slm import PatternRenderer
from napari_reflao.truth import BenchTruth

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
J = 15


@pytest.fixture
def core():
    core = UniMMCore()
    core.loadSystemConfiguration(str(SIM_CFG))
    core.setProperty("Bench", "StackSize_px", 64)  # small optics: fast tests
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Noise", "Off")
    core.setProperty("Bench", "Reflector", "Beads on mirror")
    core.setProperty("SLM", "SettleTime_ms", 0.0)
    # bright beads: rounding the expected counts (noise off) costs < 1e-4 of the frame's sum
    core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 1000.0)
    yield core
    core.unloadAllDevices()


def snap_2p(core: UniMMCore) -> np.ndarray:
    previous = core.getCameraDevice()
    core.setCameraDevice("TwoPhoton")
    try:
        core.snapImage()
        return np.asarray(core.getImage())
    finally:
        core.setCameraDevice(previous)


def show(core: UniMMCore, exc: np.ndarray | None, det: np.ndarray | None = None) -> None:
    core.setSLMImage("SLM", PatternRenderer(n_modes=J).frame(exc, det))
    core.displaySLMImage("SLM")
    core.waitForDevice("SLM")


def photons_per_frame(core: UniMMCore) -> float:
    """Photons one diffraction-limited bead gives per frame: brightness x frame time."""
    return float(core.getProperty("TwoPhoton", "Brightness_photons_per_ms")) * float(
        core.getExposure("TwoPhoton"))


def relative_signal(core: UniMMCore, frame: np.ndarray) -> float:
    """Frame sum / (beads x photons per bead): the two-photon signal the frame reports."""
    beads = int(core.getProperty("Bench", "BeadCount"))
    return float(frame.sum(dtype=np.float64)) / (beads * photons_per_frame(core))


def test_the_sim_config_has_a_two_photon_detector_of_one_focal_period(core) -> None:
    assert core.getDeviceInitializationState("TwoPhoton") == (
        DeviceInitializationState.InitializedSuccessfully)
    assert core.getProperty("TwoPhoton", "ReflaoRole") == TWO_PHOTON_ROLE
    assert core.isPropertyReadOnly("TwoPhoton", "ReflaoRole")
    assert core.getExposure("TwoPhoton") == 100.0  # the frame time, ms
    assert float(core.getProperty("Bench", "BeadCount")) == 40
    frame = snap_2p(core)
    assert frame.shape == (128, 128) and frame.dtype == np.uint16  # 2N x 2N at N = 64


def test_a_flat_slm_on_an_ideal_unaberrated_bench_gives_the_diffraction_limit(core) -> None:
    core.setProperty("Bench", "SymmetryBreaking", "None")
    show(core, None)
    assert relative_signal(core, snap_2p(core)) == pytest.approx(1.0, abs=2e-3)  # rounding only


def test_the_frame_is_proportional_to_the_true_two_photon_signal(core) -> None:
    core.setProperty("Bench", "LayerDistance_um", 500.0)
    core.setProperty("Bench", "AberrationSpectrum", "Smooth")
    core.setProperty("Bench", "AberrationSeed", 3)
    core.setProperty("Bench", "AberrationRMS_rad", 0.8)
    core.setProperty("Bench", "BeadCount", 60)
    truth = BenchTruth(bench_of(core), n_modes=J)
    rng = np.random.default_rng(0)
    ratios = []
    for _ in range(4):
        exc = np.zeros(J)
        exc[1:] = rng.normal(scale=0.3, size=J - 1)
        show(core, exc)
        ratios.append(relative_signal(core, snap_2p(core)) / truth(exc).two_photon)
    # the SLM frame's 8-bit phase and the bench's single precision: 1e-3
    np.testing.assert_allclose(ratios, 1.0, atol=2e-3)


@pytest.mark.parametrize("noll", [5, 7, 11])
def test_the_metric_falls_monotonically_with_the_strehl_ratio_of_one_mode(core, noll) -> None:
    core.setProperty("Bench", "SymmetryBreaking", "None")
    bench = bench_of(core)
    model = bench.reference_model(n_modes=J)
    signals, strehls = [], []
    for a in (0.0, 0.3, 0.6, 0.9, 1.2):
        exc = np.zeros(J)
        exc[noll - 1] = a
        show(core, exc)
        signals.append(relative_signal(core, snap_2p(core)))
        strehls.append(float(excitation_strehl(model, exc, bench.sample)))
        assert signals[-1] == pytest.approx(float(two_photon_signal(model, exc, bench.sample)),
                                            abs=3e-3)
    assert np.all(np.diff(strehls) < 0) and np.all(np.diff(signals) < 0)


def test_shot_noise_is_poisson(core) -> None:
    core.setProperty("Bench", "Noise", "On")
    core.setProperty("Bench", "NoiseSeed", 11)
    core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 0.5)  # 50 photons per bead
    show(core, None)
    bench = bench_of(core)
    mean = bench.two_photon_expected() * photons_per_frame(core)
    frames = np.stack([snap_2p(core).astype(float) for _ in range(12)])
    lit = mean > 5  # where the Poisson variance is well above the integer rounding
    z2 = (frames[:, lit] - mean[lit]) ** 2 / mean[lit]
    assert z2.mean() == pytest.approx(1.0, abs=0.05)  # variance = mean
    assert frames.mean(axis=0)[lit].mean() == pytest.approx(mean[lit].mean(), rel=0.01)
    assert not np.array_equal(frames[0], frames[1])


def test_counts_scale_with_frame_time_and_brightness_and_add_the_dark_level(core) -> None:
    core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 100.0)  # no pixel near 65535
    show(core, None)
    base = snap_2p(core).sum(dtype=np.float64)
    core.setExposure("TwoPhoton", 300.0)
    assert snap_2p(core).sum(dtype=np.float64) == pytest.approx(3 * base, rel=2e-3)
    core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 50.0)  # half of it
    assert snap_2p(core).sum(dtype=np.float64) == pytest.approx(1.5 * base, rel=2e-3)
    core.setProperty("TwoPhoton", "DarkCounts_per_px", 2.0)
    dark = snap_2p(core)
    assert dark.sum(dtype=np.float64) == pytest.approx(1.5 * base + 2 * dark.size, rel=2e-3)


def test_only_the_excitation_half_and_only_fluorescent_samples_count(core) -> None:
    exc = np.zeros(J)
    exc[6] = 0.8
    show(core, exc)
    frame = snap_2p(core)
    det = np.zeros(J)
    det[4:9] = 1.0
    show(core, exc, det)  # the detection half: non-descanned detection ignores it
    np.testing.assert_array_equal(snap_2p(core), frame)
    show(core, None)
    assert snap_2p(core).sum() > 1.5 * frame.sum()  # coma lowers the signal
    for reflector in ("Mirror", "Guide star"):
        core.setProperty("Bench", "Reflector", reflector)
        assert snap_2p(core).max() == 0  # a mirror and a scatterer do not fluoresce
    core.setProperty("Bench", "Reflector", "Beads in agarose")
    assert snap_2p(core).sum() > 0


def test_the_bead_field_follows_its_seed_and_count(core) -> None:
    show(core, None)
    a = snap_2p(core)
    core.setProperty("Bench", "BeadSeed", 9)
    b = snap_2p(core)
    assert not np.array_equal(a, b)
    assert b.sum(dtype=np.float64) == pytest.approx(a.sum(dtype=np.float64), rel=2e-3)
    core.setProperty("Bench", "BeadCount", 80)
    assert snap_2p(core).sum(dtype=np.float64) == pytest.approx(2 * a.sum(dtype=np.float64),
                                                                 rel=2e-3)


def test_a_simulated_fault_names_the_detector(core) -> None:
    core.setProperty("TwoPhoton", "SimulatedFault", "Timeout")
    with pytest.raises(Exception, match="TwoPhoton"):
        snap_2p(core)
