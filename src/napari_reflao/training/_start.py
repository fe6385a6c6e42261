"""Where a run starts: fresh weights, a checkpoint to resume, or a model to fine-tune.

A checkpoint is resumed only by the run that wrote it (same configuration where it matters,
same data, same number of processes), so that the resumed run is bit-identical to an
uninterrupted one. A fine-tuning run records the model it started from with that model's own
training record (its lineage), so a model file documents its whole chain of training runs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from napari_reflao.training._checkpoint import CHECKPOINT_FILE, CheckpointError, load_checkpoint

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    import torch
    from torch import nn

    from napari_reflao.network import ModelSpec
    from napari_reflao.training._config import TrainConfig
    from napari_reflao.training._distributed import _Dist
    from napari_reflao.training._sources import DataSource

_RESUME_KEYS = (
    "preset", "architecture", "arch_options", "batch_size", "lr", "betas", "eps", "weight_decay",
    "loss", "seed", "steps_per_epoch", "min_delta_rad",
)
"""The settings a resumed run must share with its checkpoint (the others may change)."""


def _new_state() -> dict[str, Any]:
    """The counters of a run that has not trained yet (what a checkpoint's ``state`` holds)."""
    return {
        "epoch": 0, "step": 0, "global_step": 0, "best_val_mae_rad": None,
        "bad_epochs": 0, "stopped_early": False, "loss_sum": 0.0, "loss_count": 0,
        "history": [],
    }


def _starting_point(
    config: TrainConfig, data: DataSource, out: Path, resume: bool, d: _Dist,
    model: nn.Module, opt: torch.optim.Optimizer, spec: ModelSpec,
) -> tuple[dict[str, Any], dict[str, Any] | None, dict[str, torch.Tensor] | None]:
    """Load the run's starting weights into ``model`` (and ``opt`` on resume).

    Returns
    -------
    (state, lineage, ema_state)
        The counters to continue from, the model this run started from (``None``: random
        weights) and a checkpoint's weight average (or ``None``).

    Raises
    ------
    CheckpointError
        ``resume`` without a matching checkpoint, or a checkpoint in ``out`` without ``resume``.
    ValueError
        ``config.init_from`` names a model of another kind or shape.
    """
    lineage: dict[str, Any] | None = None
    ema_state: dict[str, torch.Tensor] | None = None
    if resume:
        state, lineage, ema_state = _resume(config, data, out, d, model, opt)
    elif (out / CHECKPOINT_FILE).exists():
        raise CheckpointError(
            f"{out} already holds a training run; pass resume=True (--resume) to continue it or "
            "choose another output directory"
        )
    else:
        state = _new_state()
        if config.init_from is not None:
            weights, init_spec = _initial_weights(config.init_from, spec)
            model.load_state_dict(weights)
            lineage = _lineage(config.init_from, init_spec)
    if lineage is None and config.init_from is not None:  # a checkpoint from before lineage
        try:
            lineage = init_lineage(config.init_from)
        except (OSError, ValueError) as err:  # e.g. the start model is gone by now
            lineage = {"model": config.init_from, "training": None, "unreadable": str(err)}
    return state, lineage, ema_state


def _resume(
    config: TrainConfig, data: DataSource, out: Path, d: _Dist,
    model: nn.Module, opt: torch.optim.Optimizer,
) -> tuple[dict[str, Any], dict[str, Any] | None, dict[str, torch.Tensor] | None]:
    """Load the checkpoint in ``out`` after checking that this run may continue it."""
    meta, model_state, optim_state = load_checkpoint(out / CHECKPOINT_FILE)
    where = out / CHECKPOINT_FILE
    if not all(isinstance(meta.get(k), t) for k, t in (("config", dict), ("data", dict),
                                                          ("state", dict),
                                                          ("world_size", int))):
        raise CheckpointError(f"{where} lacks the config, data, state or world size of its run")
    old = meta["config"]
    new = config.to_dict()
    diff = [k for k in _RESUME_KEYS if old.get(k) != new.get(k)]
    if diff:
        raise CheckpointError(
            f"the checkpoint in {out} was written with a different configuration "
            f"({', '.join(f'{k}: {old.get(k)!r} -> {new.get(k)!r}' for k in diff)})"
        )
    if _comparable(meta["data"]) != _comparable(data.describe()):
        raise CheckpointError(f"the checkpoint in {out} was trained on different data")
    if meta["world_size"] != d.world_size:
        raise CheckpointError(
            f"the checkpoint in {out} was written by {meta['world_size']} processes; resume "
            f"with the same number (got {d.world_size}) to continue the same sample order"
        )
    try:  # tensors of another network (a checkpoint copied in from another run)
        model.load_state_dict(model_state)
        opt.load_state_dict(optim_state)
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[:2]
        raise CheckpointError(
            f"the tensors of {where} do not fit this run's network ({' '.join(first)[:200]}); "
            "choose another output directory or train without --resume"
        ) from None
    state = _new_state()
    state.update(meta["state"])
    # patience may change on resume: a stopped run goes on when it is raised
    state["stopped_early"] = (
        config.patience is not None and state["bad_epochs"] >= config.patience
    )
    return state, meta.get("init"), meta["ema_state"]


def _comparable(d: Mapping[str, Any]) -> dict[str, Any]:
    """A data description as two runs of the same data agree on it.

    Without its location (a store may move between machines), and with the rig-only fields of
    the imperfections (``beam_waist``, the static aberrations, the SLM windows) dropped where
    unset: a version that did not know a field wrote it as absent, one that did as ``None`` or
    ``[]``, and both describe the same rig (:meth:`Imperfections.to_plain
    <napari_reflao.optics.Imperfections.to_plain>`). A field that is set still counts.
    """
    from napari_reflao.optics.parameters import without_unset_rig_fields

    out = {k: v for k, v in d.items() if k != "path"}
    optics = out.get("optics")
    if isinstance(optics, dict) and isinstance(optics.get("imperfections"), dict):
        out["optics"] = {**optics,
                         "imperfections": without_unset_rig_fields(optics["imperfections"])}
    return out


def init_lineage(name_or_path: str) -> dict[str, Any]:
    """What a fine-tuning run started from: the model's name or path and its own training record.

    The record (``model.json``'s ``training``) carries its own ``init`` when that model was
    fine-tuned in turn, so a model file documents its whole chain of training runs.
    """
    from napari_reflao.network import load_model

    return _lineage(name_or_path, load_model(name_or_path)[1])


def _lineage(name_or_path: str, init_spec: ModelSpec) -> dict[str, Any]:
    return {"model": str(name_or_path), "preset": init_spec.preset,
            "metrics": dict(init_spec.metrics or {}), "training": init_spec.training}


def _initial_weights(
    name_or_path: str, spec: ModelSpec
) -> tuple[dict[str, torch.Tensor], ModelSpec]:
    """The state dict and spec of the model ``name_or_path``, checked against ``spec``.

    The weights must fit: same architecture, options, outputs, modes and input shape. The
    dataset kind may differ (e.g. network1, independent paths, fine-tuned from network2,
    coupled paths: the same network with the same exc + det outputs); the lineage in
    ``model.json`` records which kind the initial weights were trained on.
    """
    from napari_reflao.network import load_model

    module, init_spec = load_model(name_or_path)  # raises ModelFileError on a bad file
    mismatch = [
        f"{name} {getattr(init_spec, name)!r} (this run: {getattr(spec, name)!r})"
        for name in ("architecture", "outputs", "n_modes", "input_shape", "arch_options")
        if getattr(init_spec, name) != getattr(spec, name)
    ]
    if mismatch:
        raise ValueError(
            f"cannot start from {name_or_path}: it has " + ", ".join(mismatch)
            + "; choose a model with the same architecture, outputs and modes"
        )
    return module.state_dict(), init_spec
