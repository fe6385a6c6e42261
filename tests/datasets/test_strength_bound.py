"""An impossible strength bound is refused at once (issue 30, class F).

``--strength log-uniform:0.1:1e9`` on a 32 px pupil grid used to be refused only after every
sample had been checked one by one on every grid up to 1024 px: 135 s for 256 samples, growing
with ``-n``. Now the bound is checked against what the grid can sample at all before any sample
is drawn, and the search for the grid that samples a draw bisects instead of trying each size.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from napari_reflao.cli import main
from napari_reflao.datasets import Draw, draw_modulations, generate_dataset
from napari_reflao.datasets import _sampling as sampling
from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, PhaseStepError

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
ISSUE = ["simulate", "--kind", "independent", "-n", "256", "--pupil-size", "32",
         "--camera-size", "32", "--modes", "6", "--strength", "log-uniform:0.1:1e9"]


def _no_sample_checked(*args, **kwargs):
    raise AssertionError("a sample was checked: the bound should have been refused before")


def _draw_nothing(kind, seed, start, count, *args, **kwargs):
    if count:  # (a request validates its arguments with a draw of 0 samples)
        raise AssertionError("samples were drawn: the bound should have been refused before")
    return draw_modulations(kind, seed, start, count, *args, **kwargs)


def test_the_issues_command_is_refused_before_any_sample_is_checked(tmp_path, capsys,
                                                                    monkeypatch):
    monkeypatch.setattr(sampling, "_unsampled", _no_sample_checked)
    monkeypatch.setattr("napari_reflao.datasets._request.draw_modulations", _draw_nothing)
    out = tmp_path / "S"
    assert main([*ISSUE, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert ("--strength bound 1e+09 rad RMS is beyond what the 32 px pupil grid can sample: no "
            "excitation phase above 50.3 rad RMS is sampled there (a tilt of 25.1 rad") in err
    assert "no pupil grid up to 1024 px samples it" in err
    assert not out.exists()


def test_the_message_names_a_grid_that_allows_the_bound(tmp_path):
    draw = Draw.parse("fixed:120")
    with pytest.raises(PhaseStepError, match=r"no detection phase above 50\.\d rad RMS .* or use "
                                             r"a pupil grid of at least 96 px \(--pupil-size 96\)"):
        generate_dataset(tmp_path / "d.zarr", kind="detection", n_samples=8, n_modes=6,
                         params=TINY, draw=draw)
    assert not (tmp_path / "d.zarr").exists()


@pytest.mark.parametrize("n_modes", [6, 15])
def test_no_phase_above_the_limit_is_sampled(n_modes):
    # the limit's claim, tried: tilt at 45 degrees (the gentlest mix of all: 1/sqrt(2) of an
    # axis tilt's steps), the three spectra, random mixes, all scaled to just above the limit
    model = ForwardModel(TINY, Imperfections.typical(), n_modes)
    limits = sampling.strength_limits_rad(TINY, Imperfections.typical(), n_modes)
    rng = np.random.default_rng(0)
    vectors = [np.eye(n_modes)[1] + np.eye(n_modes)[2]]
    vectors += list(rng.standard_normal((200, n_modes)))
    vectors += list(draw_modulations("detection", 3, 0, 60, n_modes, draw=Draw.parse(
        "fixed:1", "recipe,smooth,tissue"))[:, 1])
    for half in ("exc", "det"):
        tilt, none_above = limits[half]
        assert none_above == pytest.approx(2 * tilt)
        # tilt's limit is exact: just below it passes, just above it is refused
        model.slm_phase(np.eye(n_modes)[1] * tilt * 0.999, half)
        with pytest.raises(PhaseStepError):
            model.slm_phase(np.eye(n_modes)[1] * tilt * 1.001, half)
        for v in vectors:
            v = np.asarray(v, dtype=float).copy()
            v[0] = 0.0
            v *= none_above * 1.0001 / np.linalg.norm(v)
            with pytest.raises(PhaseStepError):
                model.slm_phase(v, half)


@pytest.fixture
def models_made(monkeypatch) -> list[int]:
    """The pupil grid (px) of every ForwardModel made while the test runs."""
    made: list[int] = []

    class Counting(ForwardModel):
        def __init__(self, params, *args, **kwargs):
            made.append(params.pupil_size_px)
            super().__init__(params, *args, **kwargs)

    monkeypatch.setattr("napari_reflao.optics.ForwardModel", Counting)
    return made


def test_rows_no_grid_can_sample_make_no_model_of_a_larger_grid(models_made):
    # a stream (training on the fly) or a dataset with a few samples far too strong: refused
    # without trying 31 grids up to 1024 px (each a model, and an exact check of every row)
    c = draw_modulations("detection", 5, 0, 16, 6, draw=Draw.parse("fixed:1"))
    c[3, 1] *= 2000.0  # one sample at 2000 rad RMS
    with pytest.raises(PhaseStepError, match=r"1 of 16 samples .* sample 3, det path, 2000\.00 "
                                             r"rad RMS\): no grid up to 1024 px samples them"):
        sampling.check_pupil_sampling(c, TINY, Imperfections.typical())
    assert set(models_made) == {32}


def test_the_grid_search_bisects_to_the_smallest_grid(models_made):
    draw = Draw.parse("log-uniform:0.1:40", "recipe,smooth")
    c = draw_modulations("independent", 5, 0, 64, 6, draw=draw)
    with pytest.raises(PhaseStepError, match=r"use a pupil grid of \d+ px") as err:
        sampling.check_pupil_sampling(c, TINY, Imperfections.typical())
    need = int(str(err.value).split("use a pupil grid of ")[1].split(" px")[0])
    searched = [s for s in models_made if s != 32]
    assert len(searched) <= 2 * math.ceil(math.log2(need / 32)) + 1, searched
    # the smallest: every multiple of 32 below it fails, it passes (what the old walk found)
    model = ForwardModel(TINY, Imperfections.typical(), 6)
    bad = sorted({i for i, _ in sampling._unsampled(model, c)})
    for size in range(64, need + 1, 32):
        finer = ForwardModel(replace(TINY, pupil_size_px=size), Imperfections.typical(), 6)
        assert bool(sampling._unsampled(finer, c[bad])) == (size < need), size


def test_samples_beyond_any_phase_the_grid_samples_get_no_exact_check(monkeypatch):
    # reflao train --on-the-fly checks every sample of a run (tens of thousands): those far
    # beyond the grid's limit are refused on their RMS alone, without a forward-model check
    checked: list[int] = []
    real = ForwardModel.slm_phase

    def counting(self, coefficients, half="exc"):
        c = np.atleast_2d(coefficients)
        if not (c.shape[0] == c.shape[1] and np.array_equal(c, np.eye(c.shape[0]))):
            checked.append(c.shape[0])  # a check of samples (not the per-mode steps)
        return real(self, coefficients, half)

    monkeypatch.setattr(ForwardModel, "slm_phase", counting)
    c = draw_modulations("detection", 5, 0, 200, 6, draw=Draw.parse("fixed:1000"))
    with pytest.raises(PhaseStepError, match=r"200 of 200 samples .* no grid up to 1024 px"):
        sampling.check_pupil_sampling(c, TINY, Imperfections.typical())
    # none on the 32 px grid (all beyond its limit), and on the larger grids tried one batch
    # each, the strongest first: the first fails (was: every sample on every grid up to 1024)
    assert len(checked) <= 6 and sum(checked) <= 48, checked
