"""The shipped ``network1``: independent excitation and detection aberrations on a mirror.

Fine-tuned from network2's weights on the paper's independent data (the recipe at scale 0.25 in
each path, uncorrelated). What a user relies on: it loads by name, says what it was trained on,
and reads held-out stacks better than doing nothing on both paths. What it cannot do -- tell the
paths apart, which a mirror hides (docs/paper.md, "What the simulator says about separation") --
is measured by ``benchmarks/network1_separation.py``, not asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.evaluation import evaluate_model
from napari_reflao.network import SHIPPED_MODELS, load_model, resolve_model_path
from napari_reflao.training import SimulatorSource


@pytest.fixture(scope="module")
def network1():
    model, spec = load_model("network1")
    data = SimulatorSource.from_optical_params(
        spec.optical_params, "independent", spec.n_modes, seed=2026, val_size=192
    )
    return spec, evaluate_model(model, spec, data.val_batches(64), data_kind="independent")


def test_network1_loads_by_name_and_records_what_it_was_trained_on(network1):
    spec, _ = network1
    assert "network1" in SHIPPED_MODELS
    path = resolve_model_path("network1")
    assert sum(f.stat().st_size for f in path.iterdir()) <= 25 * 2**20
    assert spec.preset == "network1" and spec.kind == "independent"
    assert spec.outputs == ("exc", "det") and spec.n_modes == 28
    assert spec.training["init"]["model"] == "network2"  # fine-tuned from network2's weights
    assert spec.training["init"]["preset"] == "network2"
    assert "draw" not in spec.optical_params  # the paper's recipe, one norm


def test_network1_reads_both_paths_better_than_doing_nothing(network1):
    _, report = network1
    for path in (report.exc, report.det):
        zero = float(np.mean(path.zero_prediction_mae))
        assert zero == pytest.approx(0.17, abs=0.02)  # the recipe at scale 0.25: mean |c_j|
        assert float(np.mean(path.mae)) < 0.95 * zero
        assert float(np.mean(path.mae)) < float(np.mean(path.random_pairing_mae))
