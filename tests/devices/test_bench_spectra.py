"""The bench's sample aberration: any spectrum, any strength, through the device properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.datasets import recipe_rms
from napari_reflao.devices import bench_of, bench_sample
from napari_reflao.optics import parity_vector
from napari_reflao.optics.spectra import TISSUE_WEIGHTS

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"


def _rms(c: np.ndarray) -> float:
    return float(np.sqrt(np.sum(c[1:] ** 2)))


@pytest.fixture
def core():
    core = UniMMCore()
    core.loadSystemConfiguration(str(SIM_CFG))
    core.setProperty("Bench", "StackSize_px", 64)
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Noise", "Off")
    yield core
    core.unloadAllDevices()


def test_the_default_spectrum_is_the_recipe_at_the_strength_of_its_scale():
    s = bench_sample("mirror", aberration_scale=0.25, aberration_seed=3)
    assert s.layer_rad is not None
    assert _rms(s.layer_rad) == pytest.approx(0.25 * recipe_rms(28))
    same = bench_sample("mirror", aberration_seed=3, aberration_rms_rad=0.25 * recipe_rms(28))
    np.testing.assert_allclose(same.layer_rad, s.layer_rad)  # one vector, two ways to say it


@pytest.mark.parametrize("spectrum", ["recipe", "smooth", "tissue"])
@pytest.mark.parametrize("rms", [0.5, 2.2])
def test_any_spectrum_at_any_rms(spectrum, rms):
    s = bench_sample("mirror", aberration_seed=5, aberration_spectrum=spectrum,
                     aberration_rms_rad=rms, layer_distance_um=500.0)
    assert s.layer_rad is not None and _rms(s.layer_rad) == pytest.approx(rms)
    assert s.layer_distance_um == 500.0
    if spectrum != "recipe":
        assert np.all(s.layer_rad[:3] == 0)  # no tip / tilt


def test_an_even_smooth_aberration_has_no_odd_mode():
    s = bench_sample("mirror", aberration_seed=1, aberration_spectrum="smooth",
                     aberration_rms_rad=1.0, aberration_parity="even")
    assert np.all(s.layer_rad[parity_vector(28) < 0] == 0)


def test_bad_spectrum_or_rms_is_refused_by_name():
    with pytest.raises(ValueError, match="aberration_spectrum must be one of"):
        bench_sample("mirror", aberration_spectrum="kolmogorov")
    with pytest.raises(ValueError, match="aberration_rms_rad must be a finite number"):
        bench_sample("mirror", aberration_rms_rad=-1.0)


def test_the_device_properties_set_spectrum_and_strength(core):
    b = bench_of(core)
    core.setProperty("Bench", "AberrationSeed", 2)
    core.setProperty("Bench", "AberrationSpectrum", "Tissue")
    assert b.sample.layer_rad is None  # no strength yet: scale 0, rms 0
    core.setProperty("Bench", "AberrationRMS_rad", 0.8)
    layer = b.sample.layer_rad
    assert layer is not None and _rms(layer) == pytest.approx(0.8)
    dominant = np.array(sorted(TISSUE_WEIGHTS)) - 1
    assert np.sum(layer[dominant] ** 2) > 0.5 * 0.8**2
    core.setProperty("Bench", "AberrationRMS_rad", 0.0)
    core.setProperty("Bench", "AberrationScale", 0.1)
    assert _rms(b.sample.layer_rad) == pytest.approx(0.1 * recipe_rms(28))
    with pytest.raises(ValueError, match="not allowed"):
        core.setProperty("Bench", "AberrationSpectrum", "Kolmogorov")
