"""One source for every parameter: the GUI's forms, the API and the ``reflao`` CLI agree.

The forms take their defaults from the dataclass or function a script calls and their limits
from its metadata (``napari_reflao._forms``); these tests check the widgets against both, and the
command line's options against them, parameter by parameter. The values are remembered between
sessions (``persist=True``) and reset to the defaults.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from napari_reflao import _forms
from napari_reflao._widgets import TrainingWidget
from napari_reflao._widgets._form import Form
from napari_reflao.cli._main import build_parser

# (form, API name, CLI command, CLI option, CLI value that means the API's None)
SHARED = [
    ("training", "preset", "train", "--preset", None),
    ("training", "architecture", "train", "--arch", None),
    ("training", "epochs", "train", "--epochs", None),
    ("training", "batch_size", "train", "--batch-size", None),
    ("training", "lr", "train", "--lr", None),
    ("training", "patience", "train", "--patience", 0),
    ("training", "precision", "train", "--precision", None),
    ("training", "ema_decay", "train", "--ema", None),
    ("dataset", "kind", "simulate", "--kind", None),
    ("dataset", "n_samples", "simulate", "--n-samples", None),
    ("dataset", "scale", "simulate", "--scale", None),
    ("dataset", "seed", "simulate", "--seed", None),
    ("dataset", "n_modes", "simulate", "--modes", None),
    ("dataset", "chunk_size", "simulate", "--chunk-size", None),
    ("dataset", "backend", "simulate", "--backend", "direct"),
    ("correction", "mapping", "correct", "--mapping", None),
    ("correction", "method", "demo", "--method", None),
    ("correction", "watch_signal", "correct", "--watch-signal", None),
    ("correction", "uncertainty_threshold", "correct", "--uncertainty-threshold", 0),
    ("correction", "refine", "demo", "--refine", None),
    ("centring", "half", "calibrate", "--half", None),
    ("calibration", "model", "calibrate", "--model", None),
    ("calibration", "n_modulations", "calibrate", "--modulations", None),
]
PARAMS = {
    "training": _forms.training_params, "dataset": _forms.dataset_params,
    "correction": _forms.correction_params, "centring": _forms.centring_params,
    "calibration": _forms.calibration_params,
}


def _param(form: str, name: str) -> _forms.Param:
    return next(p for p in PARAMS[form]() if p.name == name)


def _option(command: str, flag: str) -> argparse.Action:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return next(a for a in sub.choices[command]._actions if flag in a.option_strings)


def _cli_accepts(option: argparse.Action, value: float) -> bool:
    try:
        (option.type or str)(str(value))
    except (argparse.ArgumentTypeError, ValueError):
        return False
    return True


def _probes(p: _forms.Param) -> tuple[list[float], list[float]]:
    """Values the API accepts and refuses at the edges of its limits."""
    step = 1 if p.annotation is int else (p.step or 1e-3)
    good, bad = [], []
    for limit, outside in ((p.min, -step), (p.max, step)):
        if limit is not None:
            good.append(limit)
            bad.append(limit + outside)
    for limit, inside in ((p.gt, step), (p.lt, -step)):
        if limit is not None:
            good.append(limit + inside)
            bad.append(limit)
    return good, bad


@pytest.mark.parametrize(("form", "name", "command", "flag", "cli_none"), SHARED,
                         ids=[f"{r[2]} {r[3]}" for r in SHARED])
def test_cli_api_and_gui_agree(core, qtbot, form, name, command, flag, cli_none):
    p = _param(form, name)
    gui = Form([p], f"agree-{form}")[name]
    option = _option(command, flag)
    # defaults: what a script gets without saying, unless one of them requires a value
    if option.required or p.required:
        assert option.default is None, f"{flag}: a default for a required parameter"
    else:
        cli_default = None if cli_none is not None and option.default == cli_none else \
            option.default
        assert cli_default == p.default, f"{flag}: CLI default {option.default!r}"
    assert gui.value == p.gui_default
    # choices
    if p.values is not None:
        assert tuple(gui.choices) == p.values
        if option.choices is not None:
            assert set(option.choices) == set(p.values), f"{flag}: CLI choices"
        return
    if p.annotation not in (int, float):
        return
    # limits: the widget offers nothing the API refuses, and down to the API's lowest value
    lo, hi = p.widget_range()
    assert (gui.min, gui.max) == (lo, hi)
    assert p.accepts(gui.max) and (p.accepts(gui.min) or gui.min == p.off)
    good, bad = _probes(p)
    assert all(p.accepts(v) for v in good) and not any(p.accepts(v) for v in bad)
    cli_ok = all(_cli_accepts(option, v) for v in good) and not any(
        _cli_accepts(option, v) for v in bad if v != cli_none)
    assert cli_ok, f"{flag}: the CLI's limits differ from the API's ({good} / {bad})"


@pytest.mark.parametrize("name", ["epochs", "batch_size", "lr", "patience", "seed", "ema_decay"])
def test_train_config_enforces_its_metadata(name):
    from napari_reflao.training import TrainConfig

    p = _forms.field_param(TrainConfig, name)
    good, bad = _probes(p)
    for v in good:
        TrainConfig(**{name: int(v) if p.annotation is int else v})
    for v in bad:
        with pytest.raises(ValueError, match=name):
            TrainConfig(**{name: int(v) if p.annotation is int else v})


def test_the_functions_refuse_what_the_forms_do_not_offer(tmp_path):
    from napari_reflao.correction import (
        Corrector,
        Estimate,
        centre_slm_half,
        measure_correspondence,
    )
    from napari_reflao.datasets import iter_generate

    for name, value in (("n_samples", 0), ("seed", -1), ("n_modes", 1), ("scale", -0.1),
                        ("chunk_size", 0)):
        kwargs = {"kind": "coupled", "n_samples": 2, name: value}
        with pytest.raises(ValueError):
            next(iter_generate(tmp_path / f"{name}.zarr", **kwargs))
    with pytest.raises(ValueError, match="steps"):
        centre_slm_half(None, "exc", steps=2)
    with pytest.raises(ValueError, match="n_modulations"):
        measure_correspondence(None, lambda s: s, 27, n_modes=28)

    class Scope:
        exc_rad = det_rad = np.zeros(28)

        def display(self, exc, det):
            pass

    corr = Corrector(Scope(), lambda s: {}, n_modes=28)
    gain = _param("correction", "gain")
    for value in (gain.gt, gain.max + 0.05):
        with pytest.raises(ValueError, match="gain"):
            corr.apply(Estimate(np.zeros(28), None), gain=value)
    assert math.isclose(gain.default, 1.0)


def test_the_forms_are_remembered_as_json_and_reset_to_the_defaults(core, qtbot, remembered):
    w = TrainingWidget(mmcore=core)
    qtbot.addWidget(w)
    w.params.epochs.value = 7
    w.params.precision.value = "bfloat16"
    w.params.ema_decay.value = 0.99
    w.params.dataset.value = remembered / "some.zarr"
    again = TrainingWidget(mmcore=core)  # the next napari session
    qtbot.addWidget(again)
    assert again.params.values()["epochs"] == 7 and again.config().ema_decay == 0.99
    assert again.params.text("dataset") == str(remembered / "some.zarr")
    saved = {f.name: json.loads(f.read_text()) for f in remembered.glob("*.json")}
    assert saved["napari_reflao._widgets.training.json"]["precision"] == "bfloat16"
    again.defaults_button.clicked.emit(True)
    assert again.config() == type(again.config())()  # TrainConfig's defaults
    third = TrainingWidget(mmcore=core)
    qtbot.addWidget(third)
    assert third.params.epochs.value == 10 and not third.params.text("dataset")


def test_every_widget_remembers_its_forms(core, qtbot, remembered, widget_classes):
    for cls in widget_classes:
        w = cls(mmcore=core)
        qtbot.addWidget(w)
        assert w.forms, cls.__name__
        for form in w.forms:
            form._on_change()  # written on every change
    qtbot.wait(100)  # the plots' first drawing happens before the widgets go
    names = sorted(f.name for f in remembered.iterdir())
    assert all(n.endswith(".json") for n in names) and len(names) >= 8, names


BAD_SETTINGS = [
    b"[" * 100_000,  # nested without end: json's recursion (RecursionError today)
    b'{"epochs": 7',  # cut short
    b"\xff\xfe{}",  # not UTF-8
    b"[1, 2, 3]",  # JSON, but not the object the forms write
]


@pytest.mark.parametrize("content", BAD_SETTINGS, ids=["nested", "cut", "binary", "list"])
def test_every_widget_starts_with_defaults_beside_a_bad_settings_file(
        core, qtbot, remembered, widget_classes, monkeypatch, content):
    import napari.utils.notifications

    for cls in widget_classes:  # the files a first session leaves
        w = cls(mmcore=core)
        qtbot.addWidget(w)
        for form in w.forms:
            form._on_change()
    qtbot.wait(100)
    files = sorted(remembered.glob("*.json"))
    assert len(files) >= 8
    for f in files:
        f.write_bytes(content)
    said: list[str] = []
    monkeypatch.setattr(napari.utils.notifications, "show_warning", said.append)
    for cls in widget_classes:  # the next session: every widget is built, with its defaults
        w = cls(mmcore=core)
        qtbot.addWidget(w)
        assert w.forms, cls.__name__
    qtbot.wait(100)
    for f in files:  # each bad file named once, kept aside as it was
        assert sum(f.name in line for line in said) == 1, (f.name, said)
        assert f.with_name(f.name + ".bad").read_bytes() == content
        assert not f.exists() or f.read_bytes() != content
    assert all("\n" not in line and "defaults" in line for line in said)
    training = TrainingWidget(mmcore=core)  # the third session: nothing more to say
    qtbot.addWidget(training)
    assert training.params.epochs.value == 10
    assert len(said) == len(files)
    qtbot.wait(100)  # the plots' first drawing happens before the widgets go
