"""Training (napari_reflao.training): learning, checkpoints and exact resume, data sources, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from napari_reflao.evaluation import evaluate_model
from napari_reflao.network import load_model
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams
from napari_reflao.training import (
    ArraySource,
    CheckpointError,
    EpochProgress,
    SimulatorSource,
    StepProgress,
    StoreSource,
    TrainConfig,
    TrainingDone,
    load_checkpoint,
    train,
)

TINY_OPTICS = OpticalParams(pupil_size_px=32, camera_size_px=32)
TINY_ARCH = {"padding": "same", "dense": 64}


@pytest.fixture(scope="module")
def defocus_data() -> ArraySource:
    """A tiny learnable problem: 320 stacks (3 x 32 x 32) of a mirror, Z4 in +/-1.5 rad."""
    model = ForwardModel(TINY_OPTICS, Imperfections.none(), 4, backend="torch")
    rng = np.random.default_rng(0)
    c = np.zeros((320, 2, 4), np.float32)
    c[:, 1, 3] = rng.uniform(-1.5, 1.5, 320)
    images = model.to_numpy(model.stacks(c[:, 0], c[:, 1], rng=1))
    return ArraySource(images, c, "detection", val_fraction=0.2, seed=0, name="defocus")


def _config(**kw) -> TrainConfig:
    kw.setdefault("preset", "network3")
    kw.setdefault("arch_options", TINY_ARCH)
    kw.setdefault("batch_size", 32)
    kw.setdefault("lr", 1e-3)
    kw.setdefault("patience", None)
    kw.setdefault("device", "cpu")
    return TrainConfig(**kw)


def _run(config, data, out, **kw) -> TrainingDone:
    events = list(train(config, data, out, **kw))
    assert isinstance(events[-1], TrainingDone)
    return events[-1]


def _checkpoint_tensors(out: Path) -> dict[str, torch.Tensor]:
    return load_file(out / "checkpoint.safetensors")


def _assert_same_state(a: Path, b: Path) -> None:
    ta, tb = _checkpoint_tensors(a), _checkpoint_tensors(b)
    assert ta.keys() == tb.keys()
    assert any(k.startswith("optim.") for k in ta)  # Adam moments are part of the state
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    ma, _, _ = load_checkpoint(a)
    mb, _, _ = load_checkpoint(b)
    assert ma["state"] == mb["state"]  # counters, history, early-stopping state


# ----------------------------------------------------------------------------- learning
def test_training_drives_the_validation_mae_far_below_random_pairing(defocus_data, tmp_path):
    done = _run(_config(epochs=10), defocus_data, tmp_path / "run")
    assert done.epochs_completed == 10 and len(done.history) == 10
    model, spec = load_model(done.model_path)
    assert spec.preset == "network3" and spec.n_modes == 4 and spec.input_shape == (3, 32, 32)
    assert spec.metrics["val_mae_rad"] == pytest.approx(done.best_val_mae_rad)
    report = evaluate_model(model, spec, defocus_data.val_batches(64))
    assert report.n_samples == 64 and report.exc is None
    mae = float(report.det.mae.mean())
    chance = float(report.det.random_pairing_mae.mean())
    assert mae == pytest.approx(done.best_val_mae_rad, rel=1e-4)
    assert mae < 0.3 * chance, (mae, chance)  # Z4 of +/-1.5 rad: chance is ~0.33 rad over Z2..Z4
    assert report.det.mae_per_mode[3] < 0.3 * 1.0  # E|a - b| = 1 rad for a, b ~ U(-1.5, 1.5)
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [h["val_mae_rad"] for h in history] == [h["val_mae_rad"] for h in done.history]


@pytest.fixture(params=[True, False], ids=["native-bf16", "emulated-bf16"])
def bf16_native(request, monkeypatch) -> bool:
    """The CPU's bfloat16 capability forced both ways, whatever this machine has."""
    from napari_reflao.training import _precision

    monkeypatch.setattr(_precision, "_bf16_is_native", lambda device: request.param)
    return request.param


def _maybe_warns(emulated: bool):
    """Expect the slow-bfloat16 warning exactly where it is due (none at all otherwise)."""
    import contextlib

    if emulated:
        return pytest.warns(RuntimeWarning, match="no native bfloat16 arithmetic")
    return contextlib.nullcontext()


def test_bfloat16_mixed_precision_learns_and_saves_float32_weights(defocus_data, tmp_path,
                                                                    bf16_native):
    with _maybe_warns(not bf16_native):
        done = _run(_config(epochs=10, precision="bfloat16"), defocus_data, tmp_path / "run")
    model, spec = load_model(done.model_path)
    assert spec.training["config"]["precision"] == "bfloat16"
    with safe_open(str(Path(done.model_path) / "model.safetensors"), framework="pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys()} <= {torch.float32, torch.int64}
    report = evaluate_model(model, spec, defocus_data.val_batches(64))  # float32 inference
    mae = float(report.det.mae.mean())
    assert mae == pytest.approx(done.best_val_mae_rad, rel=1e-4)  # validation ran in float32
    assert mae < 0.3 * float(report.det.random_pairing_mae.mean())  # as well as float32 learns


def test_the_precision_is_checked_and_may_change_on_resume(defocus_data, tmp_path, bf16_native):
    with pytest.raises(ValueError, match="precision must be one of 'float32', 'bfloat16'"):
        _config(precision="float16")
    _run(_config(epochs=1, steps_per_epoch=1), defocus_data, tmp_path / "run")  # never warns
    with _maybe_warns(not bf16_native):
        done = _run(_config(epochs=2, steps_per_epoch=1, precision="bfloat16"), defocus_data,
                    tmp_path / "run", resume=True)
    assert done.epochs_completed == 2


def test_events_report_steps_epochs_and_throughput(defocus_data, tmp_path):
    events = list(train(_config(epochs=2, steps_per_epoch=3), defocus_data, tmp_path / "run"))
    steps = [e for e in events if isinstance(e, StepProgress)]
    epochs = [e for e in events if isinstance(e, EpochProgress)]
    assert [(e.epoch, e.step, e.global_step) for e in steps] == [
        (0, 1, 1), (0, 2, 2), (0, 3, 3), (1, 1, 4), (1, 2, 5), (1, 3, 6)
    ]
    assert all(e.steps_per_epoch == 3 and e.samples_per_s > 0 for e in steps)
    assert [e.epoch for e in epochs] == [0, 1] and epochs[0].improved
    assert set(epochs[0].val_mae_by_path) == {"det"}
    assert isinstance(events[-1], TrainingDone) and events[-1].model is not None


def test_early_stopping_ends_training_after_patience_epochs(defocus_data, tmp_path):
    # an improvement must beat the best by 10 rad: only the first epoch counts
    done = _run(_config(epochs=10, steps_per_epoch=1, patience=2, min_delta_rad=10.0),
                defocus_data, tmp_path / "run")
    assert done.stopped_early and done.epochs_completed == 3


def test_the_learning_rate_decays_per_epoch_down_to_its_floor(defocus_data, tmp_path):
    config = _config(epochs=4, steps_per_epoch=1, lr=1e-3, lr_decay=0.5, min_lr=2e-4)
    assert [config.lr_at(e) for e in range(4)] == pytest.approx([1e-3, 5e-4, 2.5e-4, 2e-4])
    done = _run(config, defocus_data, tmp_path / "run")
    assert [h["lr"] for h in done.history] == pytest.approx([1e-3, 5e-4, 2.5e-4, 2e-4])
    _, _, optim = load_checkpoint(tmp_path / "run")
    assert optim["param_groups"][0]["lr"] == pytest.approx(2e-4)  # what the optimiser used
    late = _config(lr=1e-3, lr_decay=0.5, lr_decay_start=2)
    assert [late.lr_at(e) for e in range(5)] == pytest.approx([1e-3, 1e-3, 1e-3, 5e-4, 2.5e-4])
    with pytest.raises(ValueError, match="lr_decay must be a number in"):
        _config(lr_decay=0.0)
    with pytest.raises(ValueError, match="lr_decay must be a number in"):
        _config(lr_decay=1.5)


def test_the_decay_may_change_when_a_run_is_resumed(defocus_data, tmp_path):
    _run(_config(epochs=1, steps_per_epoch=1), defocus_data, tmp_path / "run")
    done = _run(_config(epochs=3, steps_per_epoch=1, lr_decay=0.1), defocus_data,
                tmp_path / "run", resume=True)
    assert [h["lr"] for h in done.history] == pytest.approx([1e-3, 1e-4, 1e-5])


def test_fine_tuning_starts_from_the_given_model(defocus_data, tmp_path):
    trained = _run(_config(epochs=6), defocus_data, tmp_path / "a")
    # one step at a vanishing learning rate: the validation MAE is that of the starting weights
    frozen = {"epochs": 1, "steps_per_epoch": 1, "lr": 1e-12}
    tuned = _run(_config(init_from=str(trained.model_path), **frozen), defocus_data, tmp_path / "b")
    fresh = _run(_config(**frozen), defocus_data, tmp_path / "c")
    assert tuned.history[0]["val_mae_rad"] < 1.2 * trained.best_val_mae_rad
    assert fresh.history[0]["val_mae_rad"] > 2.0 * trained.best_val_mae_rad
    _, spec = load_model(tuned.model_path)
    assert spec.training["config"]["init_from"] == str(trained.model_path)
    # the model file records the run it started from, and that run's own start: the whole chain
    init = spec.training["init"]
    assert init["model"] == str(trained.model_path) and init["training"]["epochs_completed"] == 6
    again = _run(_config(init_from=str(tuned.model_path), **frozen), defocus_data, tmp_path / "d")
    chain = load_model(again.model_path)[1].training["init"]["training"]["init"]
    assert chain["training"]["epochs_completed"] == 6 and "init" not in chain["training"]
    # the checkpoint keeps the record: a resumed run still has it when the start model is gone
    import shutil

    shutil.rmtree(trained.model_path)
    more = _run(_config(init_from=str(trained.model_path), **{**frozen, "epochs": 2}),
                defocus_data, tmp_path / "b", resume=True)
    assert load_model(more.model_path)[1].training["init"]["training"]["epochs_completed"] == 6


def test_the_weight_average_is_validated_saved_and_resumed_exactly(defocus_data, tmp_path):
    start = _run(_config(epochs=1, steps_per_epoch=2), defocus_data, tmp_path / "a")
    w0 = load_file(Path(start.model_path) / "model.safetensors")
    # one step from known weights w0 to w1: the average is 0.75 w0 + 0.25 w1, BN statistics too
    one = _run(_config(epochs=1, steps_per_epoch=1, ema_decay=0.75,
                       init_from=str(start.model_path)), defocus_data, tmp_path / "b")
    w1 = {k[6:]: v for k, v in _checkpoint_tensors(tmp_path / "b").items()
          if k.startswith("model.")}
    saved = load_file(Path(one.model_path) / "model.safetensors")
    meta, _, _ = load_checkpoint(tmp_path / "b")
    assert set(saved) == set(w0) == set(w1) == set(meta["ema_state"])
    moved = 0
    for k, v in saved.items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.75 * w0[k] + 0.25 * w1[k], rtol=1e-5, atol=1e-7), k
            moved += not torch.equal(w0[k], w1[k])
        else:
            assert torch.equal(v, w1[k]), k  # batch counters are copied
        assert torch.equal(meta["ema_state"][k], v), k  # the checkpoint holds the same average
    assert moved > 0
    model, spec = load_model(one.model_path)  # validation scored the average
    report = evaluate_model(model, spec, defocus_data.val_batches(64))
    assert float(report.det.mae.mean()) == pytest.approx(one.best_val_mae_rad, rel=1e-4)
    assert spec.training["config"]["ema_decay"] == 0.75
    # a run with an average resumes exactly, and one without may start averaging on resume
    ema = {"steps_per_epoch": 3, "ema_decay": 0.9}
    _run(_config(epochs=2, **ema), defocus_data, tmp_path / "full")
    _run(_config(epochs=1, **ema), defocus_data, tmp_path / "part")
    _run(_config(epochs=2, **ema), defocus_data, tmp_path / "part", resume=True)
    _assert_same_state(tmp_path / "full", tmp_path / "part")
    assert any(k.startswith("ema.") for k in _checkpoint_tensors(tmp_path / "full"))
    _run(_config(epochs=1, steps_per_epoch=3), defocus_data, tmp_path / "late")
    late = _run(_config(epochs=2, **ema), defocus_data, tmp_path / "late", resume=True)
    assert late.epochs_completed == 2 and load_checkpoint(tmp_path / "late")[0]["ema_state"]
    with pytest.raises(ValueError, match=r"ema_decay must be a number in \(0, 1\)"):
        _config(ema_decay=1.0)


def test_fine_tuning_refuses_a_model_of_another_shape(defocus_data, tmp_path):
    trained = _run(_config(epochs=1, steps_per_epoch=1), defocus_data, tmp_path / "a")
    narrow = {"padding": "same", "dense": 32}
    other = _config(init_from=str(trained.model_path), arch_options=narrow)
    with pytest.raises(ValueError, match=r"cannot start from .*arch_options"):
        _run(other, defocus_data, tmp_path / "b")
    with pytest.raises(ValueError, match="no model at"):
        _run(_config(init_from=str(tmp_path / "missing")), defocus_data, tmp_path / "c")


def test_fine_tuning_may_start_from_a_model_of_another_data_kind(defocus_data, tmp_path):
    # network1 (independent paths) from network2 weights (coupled paths): the same network,
    # the same exc + det outputs; the lineage records what the weights were trained on
    d = defocus_data

    def data(kind):
        return ArraySource(d.images, d.coefficients, kind, val_fraction=0.2, seed=0)

    coupled = _run(_config(preset="network2", epochs=1, steps_per_epoch=2), data("coupled"),
                   tmp_path / "n2")
    tuned = _run(_config(preset="network1", epochs=1, steps_per_epoch=2,
                         init_from=str(coupled.model_path)), data("independent"), tmp_path / "n1")
    spec = load_model(tuned.model_path)[1]
    assert spec.kind == "independent"
    assert spec.training["init"]["preset"] == "network2"
    # a model with other outputs still does not fit
    detection = _run(_config(epochs=1, steps_per_epoch=1), d, tmp_path / "n3")
    with pytest.raises(ValueError, match=r"cannot start from .*outputs"):
        _run(_config(preset="network1", init_from=str(detection.model_path)),
             data("independent"), tmp_path / "bad")


def test_preset_and_data_kind_must_agree(defocus_data, tmp_path):
    with pytest.raises(ValueError, match="preset network1 trains on 'independent' data"):
        _run(_config(preset="network1"), defocus_data, tmp_path / "run")


# ----------------------------------------------------------------------------- resume
def test_resume_after_an_interruption_equals_an_uninterrupted_run(defocus_data, tmp_path):
    config = _config(epochs=3, steps_per_epoch=4)
    _run(config, defocus_data, tmp_path / "straight")
    for event in train(config, defocus_data, tmp_path / "crashed"):
        if isinstance(event, EpochProgress):
            break  # "crash" after the first epoch (its checkpoint is written)
    assert load_checkpoint(tmp_path / "crashed")[0]["state"]["epoch"] == 1
    done = _run(config, defocus_data, tmp_path / "crashed", resume=True)
    assert done.epochs_completed == 3
    _assert_same_state(tmp_path / "straight", tmp_path / "crashed")


def test_resume_from_a_mid_epoch_checkpoint_equals_an_uninterrupted_run(defocus_data, tmp_path):
    config = _config(epochs=2, steps_per_epoch=5, checkpoint_every_steps=3)
    _run(config, defocus_data, tmp_path / "straight")
    for event in train(config, defocus_data, tmp_path / "crashed"):
        if isinstance(event, StepProgress) and event.global_step == 4:
            break  # last checkpoint: step 3 of epoch 0; step 4 is lost
    meta = load_checkpoint(tmp_path / "crashed")[0]
    assert (meta["state"]["epoch"], meta["state"]["step"]) == (0, 3)
    _run(config, defocus_data, tmp_path / "crashed", resume=True)
    _assert_same_state(tmp_path / "straight", tmp_path / "crashed")


def test_a_run_is_never_overwritten_and_resumes_only_the_same_configuration(defocus_data, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(CheckpointError, match="no checkpoint"):
        _run(_config(epochs=1), defocus_data, out, resume=True)
    _run(_config(epochs=1, steps_per_epoch=2), defocus_data, out)
    with pytest.raises(CheckpointError, match="already holds a training run"):
        _run(_config(epochs=1, steps_per_epoch=2), defocus_data, out)
    with pytest.raises(CheckpointError, match=r"different configuration \(lr: 0.001 -> 0.01\)"):
        _run(_config(epochs=2, steps_per_epoch=2, lr=1e-2), defocus_data, out, resume=True)
    other = ArraySource(defocus_data.images[::-1].copy(), defocus_data.coefficients[::-1].copy(),
                        "detection", val_fraction=0.2)
    with pytest.raises(CheckpointError, match="different data"):
        _run(_config(epochs=2, steps_per_epoch=2), other, out, resume=True)
    done = _run(_config(epochs=2, steps_per_epoch=2), defocus_data, out, resume=True)
    assert done.epochs_completed == 2  # more epochs: the run goes on


def test_a_run_resumes_across_versions_that_describe_an_unset_rig_field_differently(tmp_path):
    # A checkpoint written before the SLM windows existed lacks their keys; one written by a
    # version that knew them holds None. Both are the same rig: the run must go on. A field
    # that is set (another beam) is other data and is refused.
    import copy

    from napari_reflao.optics import Imperfections

    class Described(SimulatorSource):
        def __init__(self, edit, **kw):
            super().__init__("independent", 4, scale=0.1, params=TINY_OPTICS,
                             camera=CameraModel(), seed=3, val_size=8, **kw)
            self.edit = edit

        def describe(self):
            d = copy.deepcopy(super().describe())
            self.edit(d["optics"]["imperfections"])
            return d

    def older(imp):
        for k in ("exc_window", "det_window"):
            imp.pop(k, None)
        imp["beam_waist"], imp["exc_static_rad"] = None, []

    out = tmp_path / "run"
    config = _config(preset="network1", epochs=1, steps_per_epoch=2, batch_size=4)
    _run(config, Described(older), out)
    more = _config(preset="network1", epochs=2, steps_per_epoch=2, batch_size=4)
    wider = Described(lambda imp: None,
                      imperfections=replace(Imperfections.typical(), beam_waist=0.9))
    with pytest.raises(CheckpointError, match="different data"):
        _run(more, wider, out, resume=True)
    done = _run(more, Described(lambda imp: None), out, resume=True)
    assert done.epochs_completed == 2


def test_a_checkpoint_is_safetensors_with_json_counters_and_refuses_corruption(
    defocus_data, tmp_path
):
    out = tmp_path / "run"
    _run(_config(epochs=1, steps_per_epoch=2), defocus_data, out)
    path = out / "checkpoint.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["napari_reflao.checkpoint"])
        names = list(f.keys())
    assert meta["state"]["global_step"] == 2 and meta["config"]["lr"] == 1e-3
    assert any(n.startswith("model.") for n in names)
    assert any(n.startswith("optim.state.") for n in names)
    _, _, optim_state = load_checkpoint(out)
    assert set(optim_state) == {"state", "param_groups"}
    assert optim_state["param_groups"][0]["betas"] == (0.9, 0.999)
    raw = bytearray(path.read_bytes())
    raw[-10] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="do not match their recorded digest"):
        load_checkpoint(out)
    path.write_bytes(bytes(raw[: len(raw) // 3]))
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(out)


# ----------------------------------------------------------------------------- data sources
def _tiny_stream(**kw) -> SimulatorSource:
    kw.setdefault("seed", 3)
    kw.setdefault("val_size", 8)
    return SimulatorSource("independent", 4, scale=0.1, params=TINY_OPTICS,
                           camera=CameraModel(), **kw)


def test_the_on_the_fly_stream_is_a_pure_function_of_seed_and_step():
    src = _tiny_stream()
    src.setup(torch.device("cpu"), 0, 1)
    (a_img, a_c), = src.train_batches(0, 0, 1, 5, 4)
    b_img, b_c = src.render(8 + 5 * 4, 4)  # after the 8 validation samples, step 5 of batch 4
    assert a_img.dtype == torch.uint8 and a_img.shape == (4, 3, 32, 32)
    assert torch.equal(a_img, b_img) and torch.equal(a_c, b_c)  # noise included
    (c_img, _), = src.train_batches(0, 0, 1, 6, 4)
    assert not torch.equal(a_img, c_img)
    val = list(src.val_batches(3))
    assert [len(v[1]) for v in val] == [3, 3, 2]
    assert all(torch.equal(x[0], y[0]) for x, y in zip(val, src.val_batches(3), strict=True))
    # two processes draw different samples at the same step; the validation set is split
    r1 = _tiny_stream()
    r1.setup(torch.device("cpu"), 1, 2)
    (d_img, _), = r1.train_batches(0, 0, 1, 5, 4)
    assert torch.equal(d_img, src.render(8 + (5 * 2 + 1) * 4, 4)[0])
    assert sum(len(v[1]) for v in r1.val_batches(8)) == 4


def test_training_on_the_fly_records_the_optics_in_the_model(tmp_path):
    src = _tiny_stream()
    config = _config(preset="network1", epochs=1, steps_per_epoch=2, batch_size=4)
    done = _run(config, src, tmp_path / "run")
    _, spec = load_model(done.model_path)
    assert spec.kind == "independent" and spec.outputs == ("exc", "det")
    assert spec.optical_params["optics"]["params"]["camera_size_px"] == 32
    assert spec.training["data"]["source"] == "simulator"
    again = SimulatorSource.from_optical_params(spec.optical_params, "independent", 4,
                                                seed=3, val_size=8)
    assert again.describe() == src.describe()


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    from napari_reflao.datasets import generate_dataset

    path = tmp_path_factory.mktemp("store") / "d.zarr"
    generate_dataset(path, kind="detection", n_samples=40, scale=0.1, seed=2, n_modes=4,
                     params=TINY_OPTICS, chunk_size=8)
    return path


def test_training_reads_a_dataset_store(tiny_store, tmp_path):
    src = StoreSource(tiny_store, val_fraction=0.2, seed=0)
    assert (src.kind, src.n_modes, src.input_shape) == ("detection", 4, (3, 32, 32))
    assert len(src.train_idx) == 32 and len(src.val_idx) == 8
    done = _run(_config(epochs=2, batch_size=8), src, tmp_path / "run")
    assert done.history[-1]["global_step"] == 8  # 32 training samples / 8 per step, 2 epochs
    _, spec = load_model(done.model_path)
    assert spec.optical_params["optics"]["params"]["pupil_size_px"] == 32
    assert spec.training["data"]["attrs"]["seed"] == 2
    # the recorded optics are enough to simulate fresh held-out data for this model
    again = SimulatorSource.from_optical_params(spec.optical_params, "detection", 4, val_size=2)
    assert again.params == TINY_OPTICS and again.scale == 0.1


def test_resume_on_a_store_in_mid_epoch_equals_an_uninterrupted_run(tiny_store, tmp_path):
    src = StoreSource(tiny_store, val_fraction=0.2, seed=0)
    config = _config(epochs=2, batch_size=4, checkpoint_every_steps=3)
    _run(config, src, tmp_path / "straight")
    for event in train(config, src, tmp_path / "crashed"):
        if isinstance(event, StepProgress) and event.global_step == 11:
            break  # last checkpoint at step 9 = step 1 of epoch 1
    assert load_checkpoint(tmp_path / "crashed")[0]["state"]["step"] == 1
    _run(config, src, tmp_path / "crashed", resume=True)
    _assert_same_state(tmp_path / "straight", tmp_path / "crashed")


def test_a_store_epoch_gives_each_process_its_own_chunks(tiny_store):
    blocks = []
    for rank in (0, 1):
        src = StoreSource(tiny_store, val_fraction=0.2, seed=0)
        src.setup(torch.device("cpu"), rank, 2)
        blocks.append(src._epoch_block(0))
        batches = list(src.train_batches(0, 0, src.train_steps(4), 0, 4))
        assert len(batches) == src.train_steps(4) == 4
    assert len(blocks[0]) == len(blocks[1]) == 16
    assert not set(blocks[0]) & set(blocks[1])
    assert len(np.unique(blocks[0] // 8)) <= 3  # a contiguous run of chunks, not every chunk


# ----------------------------------------------------------------------------- DDP
def test_two_processes_with_gloo_finish_with_identical_weights(tmp_path):
    worker = Path(__file__).with_name("_ddp_train.py")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         str(worker), str(tmp_path)],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = load_file(tmp_path / "rank0.safetensors")
    b = load_file(tmp_path / "rank1.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    meta, saved, _ = load_checkpoint(tmp_path / "run")
    assert meta["world_size"] == 2 and meta["state"]["global_step"] == 6
    assert all(torch.equal(saved[k], a[k]) for k in a)  # rank 0 wrote what both hold
