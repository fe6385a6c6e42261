"""The range-trained models (``network3-range``, ``network2-range``): fine-tuned from the recipe
models over a range of strengths (log-uniform, with near-zero residuals) and spectra.

What they add, checked on fresh held-out samples of their own recorded draw (a seed training
never used): they load by name beside the recipe models, record their draw, and -- unlike a
recipe model -- predict a small residual better than doing nothing.
"""

from __future__ import annotations

import pytest

from napari_reflao.datasets import Draw
from napari_reflao.evaluation import evaluate_model
from napari_reflao.network import load_model, resolve_model_path
from napari_reflao.training import SimulatorSource

RANGE = {"network3-range": ("network3", "detection", "det"),
         "network2-range": ("network2", "coupled", "exc")}


def _installed(name: str) -> bool:
    try:
        return (resolve_model_path(name) / "model.json").is_file()
    except ValueError:
        return False


@pytest.fixture(scope="module", params=[n for n in sorted(RANGE) if _installed(n)])
def shipped(request):
    name = request.param
    _, kind, path = RANGE[name]
    model, spec = load_model(name)
    data = SimulatorSource.from_optical_params(
        spec.optical_params, kind, spec.n_modes, seed=2025, val_size=256
    )
    spectra = data.spectra(0, 256)
    report = evaluate_model(model, spec, data.val_batches(64), data_kind=kind, spectra=spectra)
    return name, spec, getattr(report, path)


def test_a_range_model_loads_by_name_beside_its_recipe_model_and_records_its_draw(shipped):
    name, spec, _ = shipped
    base, kind, _ = RANGE[name]
    assert spec.preset == base and spec.kind == kind and spec.n_modes == 28
    draw = Draw.from_plain(spec.optical_params["draw"])
    assert draw.strength == "log-uniform" and draw.near_zero > 0
    assert set(draw.spectra) == {"recipe", "smooth", "tissue"}
    assert spec.training["init"]["model"] == base  # fine-tuned from the recipe model
    recipe = load_model(base)[1]  # the recipe model stays loadable by name
    assert "draw" not in recipe.optical_params


def test_a_range_model_predicts_small_residuals_better_than_doing_nothing(shipped):
    _, _, path = shipped
    weak = path.strata["rms"][0]  # RMS below 0.25 rad: the closed loop's later stacks
    assert weak["low_rad"] == 0.0 and weak["n"] >= 60
    assert weak["mae"] < weak["zero_prediction_mae"], weak
    strong = [st for st in path.strata["rms"] if st["low_rad"] >= 1.0]
    for st in strong:
        assert st["mae"] < 0.7 * st["zero_prediction_mae"], st
    assert set(path.strata["spectrum"]) == {"recipe", "smooth", "tissue"}
