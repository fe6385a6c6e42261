"""Training checkpoints: one safetensors file of tensors with JSON metadata, never pickled.

The optimiser state, a nest of dicts, lists and tensors, is stored as a JSON skeleton whose
leaves name tensors of the file; a SHA-256 digest of all the tensors, kept in the metadata,
tells a corrupted file from a good one. A checkpoint is replaced atomically.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    import os
    from collections.abc import Mapping

    from torch import nn

CHECKPOINT_FILE = "checkpoint.safetensors"
"""File name of the latest state in a run directory."""

_CKPT_FORMAT = "napari-reflao-checkpoint"
_CKPT_VERSION = 2  # 2: the metadata has a digest of its own (``meta_sha256``)
_CKPT_KEY = "napari_reflao.checkpoint"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupted, or belongs to a different run."""



def _flatten(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """JSON skeleton of ``obj`` with its tensors moved to ``tensors`` (no pickling)."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {"__dict__": [[k, _flatten(v, f"{prefix}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        tag = "__tuple__" if isinstance(obj, tuple) else "__list__"
        return {tag: [_flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a checkpoint")


def _unflatten(obj: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__dict__" in obj:
            return {k: _unflatten(v, tensors) for k, v in obj["__dict__"]}
        if "__tuple__" in obj:
            return tuple(_unflatten(v, tensors) for v in obj["__tuple__"])
        if "__list__" in obj:
            return [_unflatten(v, tensors) for v in obj["__list__"]]
        if "__float__" in obj:
            return float(obj["__float__"])
    return obj


def _tensor_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k]
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode() + str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _meta_digest(meta: Mapping[str, Any]) -> str:
    """SHA-256 of the metadata (all but this digest), in a canonical JSON form."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _save_checkpoint(
    path: Path, model: nn.Module, opt: torch.optim.Optimizer, meta: dict[str, Any],
    ema: nn.Module | None = None,
) -> None:
    """Write ``model``, ``opt`` and the weight average ``ema`` with the run's JSON ``meta``.

    Atomically, with the permissions the umask gives
    (:func:`~napari_reflao.network._files.write_safetensors`): a full disk raises an
    ``OSError`` naming ``path`` and leaves the previous checkpoint intact.
    """
    from napari_reflao.network._files import write_safetensors

    tensors: dict[str, torch.Tensor] = {}
    for prefix, module in (("model", model), ("ema", ema)):
        if module is not None:
            tensors.update({
                f"{prefix}.{k}": v.detach().cpu().contiguous().clone()
                for k, v in module.state_dict().items()
            })
    optim_tensors: dict[str, torch.Tensor] = {}
    meta = {
        "format": _CKPT_FORMAT, "format_version": _CKPT_VERSION, **meta,
        "optimizer": _flatten(opt.state_dict(), "optim", optim_tensors),
    }
    tensors.update(optim_tensors)
    meta["tensors_sha256"] = _tensor_digest(tensors)
    meta["meta_sha256"] = _meta_digest(meta)
    write_safetensors(path, tensors, {_CKPT_KEY: json.dumps(meta, allow_nan=False)})


def load_checkpoint(
    path: str | os.PathLike[str],
) -> tuple[dict[str, Any], dict[str, torch.Tensor], Any]:
    """Read a training checkpoint without unpickling anything.

    Parameters
    ----------
    path
        ``OUT/checkpoint.safetensors`` (or the run directory ``OUT``).

    Returns
    -------
    (meta, model_state, optimizer_state)
        JSON metadata (counters, config, data description, model spec), the model's
        ``state_dict`` and the optimizer's ``state_dict``. ``meta["ema_state"]`` is the
        ``state_dict`` of the weight average (:attr:`TrainConfig.ema_decay`), or ``None``.

    Raises
    ------
    CheckpointError
        Missing, truncated or corrupted file.
    """
    from safetensors import SafetensorError, safe_open

    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_FILE
    if not p.is_file():
        raise CheckpointError(f"no checkpoint at {p}")
    try:
        with safe_open(str(p), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"{p} is not a readable checkpoint (truncated?): {exc}") from None
    try:
        meta = json.loads(header[_CKPT_KEY])
    except (KeyError, ValueError, RecursionError):  # JSONDecodeError is a ValueError
        raise CheckpointError(f"{p} carries no napari-reflao checkpoint metadata") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{p} carries no napari-reflao checkpoint metadata")
    version = meta.get("format_version")
    if meta.get("format") != _CKPT_FORMAT or not (
        isinstance(version, int) and 1 <= version <= _CKPT_VERSION
    ):
        raise CheckpointError(f"{p}: unsupported checkpoint format {meta.get('format')!r}")
    if _tensor_digest(tensors) != meta.get("tensors_sha256"):
        raise CheckpointError(f"{p}: the tensors do not match their recorded digest (corrupted)")
    if (version != 1 or "meta_sha256" in meta) and meta.get("meta_sha256") != _meta_digest(meta):
        raise CheckpointError(  # version 1 (before the digest) is read as it was
            f"{p}: the metadata does not match its recorded digest (edited or corrupted)"
        )
    if not isinstance(meta.get("optimizer"), dict):
        raise CheckpointError(f"{p} carries no optimizer state")
    model_state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        optim_state = _unflatten(meta.pop("optimizer"), tensors)
    except (KeyError, TypeError, ValueError, RecursionError):
        raise CheckpointError(f"{p}: the optimizer state is not one this version wrote") from None
    meta["ema_state"] = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")} or None
    return meta, model_state, optim_state

