"""The shipped default models (``napari_reflao/models/network2``, ``network3``).

They are trained by ``scripts/train_shipped.sh``; these tests check what a user relies on: they
load by name, fit in the package, carry their provenance, and predict held-out simulated
stacks far better than chance (fresh samples drawn with the optics recorded in each model, from
a seed the training never used).
"""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.evaluation import evaluate_model
from napari_reflao.network import load_model, resolve_model_path
from napari_reflao.training import SimulatorSource

SHIPPED = {"network2": "coupled", "network3": "detection"}


@pytest.fixture(scope="module", params=sorted(SHIPPED))
def shipped(request):
    name = request.param
    model, spec = load_model(name)
    data = SimulatorSource.from_optical_params(
        spec.optical_params, SHIPPED[name], spec.n_modes, seed=2024, val_size=192
    )
    report = evaluate_model(model, spec, data.val_batches(64), data_kind=SHIPPED[name])
    return name, spec, report


def test_a_shipped_model_loads_by_name_and_fits_in_the_package(shipped):
    name, spec, _ = shipped
    path = resolve_model_path(name)
    size = sum(f.stat().st_size for f in path.iterdir())
    assert size <= 25 * 2**20, f"{name} is {size / 2**20:.1f} MB (limit 25 MB)"
    assert spec.preset == name and spec.n_modes == 28 and spec.input_shape == (3, 192, 192)
    training = spec.training
    assert training["data"]["n_samples"] >= 40_000
    epochs, run = 0, training  # fine-tuned models carry the runs they started from
    while run is not None:
        epochs += run["epochs_completed"]
        run = run.get("init", {}).get("training")
    assert epochs >= 5
    assert spec.metrics["val_mae_rad"] < 0.15  # radians, per coefficient (random: ~0.25)


def test_a_shipped_model_predicts_held_out_stacks_far_better_than_chance(shipped):
    name, _, report = shipped
    assert report.n_samples == 192
    # network3 predicts the detection path; network2 both, and mirror mode uses its excitation
    path = report.det if name == "network3" else report.exc
    mae = float(np.mean(path.mae))
    chance = float(np.mean(path.random_pairing_mae))
    zero = float(np.mean(path.zero_prediction_mae))  # doing nothing
    assert zero == pytest.approx(0.17, abs=0.02)  # the recipe at scale 0.25: mean |c_j|
    assert 0.15 < chance < 0.3
    if name == "network3":
        assert mae < 0.3 * chance, (mae, chance)  # shipped: 0.19 on 2 000 held-out samples
    else:
        # a mirror network sees even modes (the mirror doubles them) much better than odd ones,
        # whose excitation/detection split the cameras barely sense (docs/sensing.md)
        assert mae < 0.6 * chance, (mae, chance)  # shipped: 0.48
        assert path.mae_even < 0.4 * zero, (path.mae_even, zero)  # shipped: 0.31
        assert path.mae_even < path.mae_odd
