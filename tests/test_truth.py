"""The bench truth (napari_reflao.truth): the true excitation focus of an SLM pattern."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.devices import SimulatedBench
from napari_reflao.optics import Imperfections, OpticalParams, PhaseStepError, Sample
from napari_reflao.truth import BenchTruth

J = 11
PARAMS = OpticalParams(pupil_size_px=64, camera_size_px=64)


def test_a_flat_unaberrated_bench_is_diffraction_limited():
    bench = SimulatedBench(PARAMS, Imperfections.none(), prerender=False)
    m = BenchTruth(bench, J)(None, focus_px=16)
    assert m.strehl == pytest.approx(1.0, abs=1e-9)
    assert m.two_photon == pytest.approx(1.0, abs=1e-9)
    assert m.rms_rad == 0.0
    assert m.focus.shape == (16, 16) and m.focus.dtype == np.float32
    peak = np.unravel_index(np.argmax(m.focus), m.focus.shape)
    assert all(7 <= i <= 8 for i in peak)  # the focus sits in the middle of the crop


def test_the_conjugate_pattern_undoes_the_sample_aberration():
    layer = np.zeros(J)
    layer[[3, 4, 10]] = [0.6, -0.5, 0.4]
    bench = SimulatedBench(PARAMS, Imperfections.none(), sample=Sample(layer_rad=layer),
                           prerender=False)
    truth = BenchTruth(bench, J)
    before, after = truth(None), truth(-layer)
    assert before.strehl < 0.6 and before.two_photon < 1
    assert before.rms_rad == pytest.approx(np.linalg.norm(layer[1:]))
    assert after.strehl == pytest.approx(1.0, abs=1e-9) and after.rms_rad == pytest.approx(0)
    bench.sample = Sample()  # the sample is read at each call
    assert truth(None).strehl == pytest.approx(1.0, abs=1e-9)


def test_a_pattern_the_grid_cannot_sample_is_refused_and_a_finer_grid_takes_it():
    bench = SimulatedBench(PARAMS, Imperfections.none(), prerender=False)
    steep = np.zeros(J)
    steep[10] = 12.0
    with pytest.raises(PhaseStepError):
        BenchTruth(bench, J)(steep)
    fine = BenchTruth(bench, J, pupil_size_px=256)(steep)
    assert 0 < fine.strehl < 1
