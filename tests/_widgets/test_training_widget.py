from __future__ import annotations

import json

from napari_reflao._widgets import TrainingWidget
from napari_reflao.network import load_model


def _form(w, store, out, epochs=1):
    w.params.dataset.value = store
    w.params.arch_options.value = json.dumps({"dense": 64})
    w.params.epochs.value = epochs
    w.params.batch_size.value = 4
    w.params.patience.value = 0  # off
    w.params.out.value = out


def test_one_epoch_trains_a_model_and_draws_the_loss(tiny_stores, core, qtbot, tmp_path,
                                                     wait_idle, errors):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tiny_stores["coupled"], tmp_path / "run")
    assert w.params.preset.value == "network2"  # chosen from the store's kind
    with qtbot.waitSignal(w.rig.model_ready, timeout=60_000) as ready:
        w.train()
    wait_idle(w)
    assert not errors
    _, spec = load_model(ready.args[0])
    assert spec.preset == "network2" and spec.input_shape == (3, 192, 192)
    assert len(w.plot.losses) >= 2 and len(w.plot.val) == 1
    assert "best val MAE" in w.status.text()
    assert w.progress.value == w.progress.max == 1


def test_resume_continues_with_more_epochs(tiny_stores, core, qtbot, tmp_path, wait_idle,
                                          errors):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tiny_stores["detection"], tmp_path / "run")
    assert w.params.preset.value == "network3"
    w.train()
    wait_idle(w, 60_000)
    w.params.epochs.value = 2
    w.resume_button.clicked.emit(True)
    wait_idle(w, 60_000)
    assert not errors
    assert [h["epoch"] for h in w.result.history] == [0, 1]
    # a second fresh run into the same folder is refused, with the reason
    w.train()
    wait_idle(w)
    assert errors and "already holds a training run" in errors[-1]


def test_precision_and_weight_average_reach_the_run(tiny_stores, core, qtbot, tmp_path,
                                                    wait_idle, errors):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    assert w.config().precision == "float32" and w.config().ema_decay is None  # the defaults
    _form(w, tiny_stores["detection"], tmp_path / "run")
    w.params.precision.value = "bfloat16"
    w.params.ema_decay.value = 0.99
    w.train()
    wait_idle(w, 60_000)
    assert not errors
    _, spec = load_model(w.result.model_path)
    assert spec.training["config"]["precision"] == "bfloat16"
    assert spec.training["config"]["ema_decay"] == 0.99


def test_bad_options_are_reported_not_raised(core, qtbot, errors):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    w.params.arch_options.value = "{dense: 64"
    w.train()
    assert errors and "JSON" in errors[-1]


def test_cancel_stops_after_the_current_step(tiny_stores, core, qtbot, tmp_path, wait_idle,
                                             errors):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tiny_stores["coupled"], tmp_path / "run", epochs=50)
    w.train()
    qtbot.waitUntil(lambda: len(w.plot.val) >= 1, timeout=60_000)  # one epoch checkpointed
    w.cancel_button.clicked.emit(True)
    wait_idle(w)
    assert not errors and w.result is None
    assert "Resume" in w.status.text() and len(w.plot.val) < 50
