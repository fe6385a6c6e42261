"""Store a trained model the way napari-reflao ships it: float16 weights, lineage recorded.

    python scripts/ship_model.py RUN/model src/napari_reflao/models/NAME
    python scripts/ship_model.py src/napari_reflao/models/NAME          # in place

Reads a model directory written by ``reflao train`` (float32) and its variance head, if it has
one (``uncertainty.json`` + ``uncertainty.safetensors``), and writes DEST with the weight
tensors of two or more dimensions in float16 (``save_model(..., weights_dtype="float16")``):
half the size, loaded into float32. What changes is recorded, so the chain stays traceable:

- ``model.json``: a new ``weights_sha256``, and ``training.weights_storage`` naming the dtype
  and the SHA-256 of the float32 file it was made from;
- ``uncertainty.json``: ``model_weights_sha256`` regenerated (the head belongs to the new file,
  otherwise the loader would call it stale), its own ``weights_sha256``, and a
  ``weights_storage`` record with both float32 hashes.

It prints, on ``--check N`` stacks (default 64: seeded 8-bit noise, or the first of a store
with ``--data``), how far the stored model's
predictions and sigmas moved from the float32 original's (radians). Which files may be
committed, and when: docs/networks.md, "Committing a model file".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao import __version__
from napari_reflao.network import load_model, load_uncertainty, save_model, save_uncertainty
from napari_reflao.network._files import (
    METADATA_FILE,
    UNCERTAINTY_METADATA_FILE,
    WEIGHTS_DTYPES,
)

if TYPE_CHECKING:
    import torch

    from napari_reflao.network.spec import ModelSpec

RULE = "tensors of two or more dimensions in float16, the others float32; loaded as float32"


def _record(path: Path, name: str) -> dict:
    return json.loads((path / name).read_text(encoding="utf-8"))


def _outputs(model: torch.nn.Module, spec: ModelSpec, stacks: np.ndarray) -> np.ndarray:
    """Predictions and, with a head, sigmas of every output path, side by side (radians)."""
    from napari_reflao.network import predict

    out = predict(model, spec, stacks)
    keys = [k for k in ("exc", "det", "exc_sigma", "det_sigma") if out.get(k) is not None]
    return np.stack([out[k] for k in keys]).astype(np.float64)


def _has_head(model: torch.nn.Module) -> bool:
    from napari_reflao.network import uncertainty_head

    return uncertainty_head(model) is not None


def _check_stacks(spec: ModelSpec, n: int, data: Path | None) -> np.ndarray:
    """``n`` stacks: the first of a dataset store, or seeded random 8-bit noise without one."""
    if data is not None:
        from napari_reflao.datasets import open_store

        images, _ = open_store(data).read(0, n)
        return images
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (n, *spec.input_shape), dtype=np.uint8)


def ship(
    src: Path, dest: Path, dtype: str = "float16", check: int = 64, data: Path | None = None
) -> dict:
    """Write ``src``'s model (and head) to ``dest`` in ``dtype`` storage; returns a report.

    Parameters
    ----------
    src, dest
        Model directories (may be the same: converted in place).
    dtype
        One of ``WEIGHTS_DTYPES``.
    check
        Stacks to compare the predictions on; 0 skips the check.
    data
        A dataset store to take those stacks from (its first ``check``); default: seeded
        random 8-bit noise.

    Returns
    -------
    dict
        Sizes (bytes), hashes, and the largest and mean change of the predictions and sigmas
        (radians).
    """
    if dtype not in WEIGHTS_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(WEIGHTS_DTYPES)}, got {dtype!r}")
    model, spec = load_model(src)
    f32_sha = _record(src, METADATA_FILE)["weights_sha256"]
    storage = dict(spec.training.get("weights_storage") or {})
    # converting a converted model keeps the first float32 file as the origin
    origin = storage.get("float32_weights_sha256", f32_sha)
    head = head_meta = None
    if (src / UNCERTAINTY_METADATA_FILE).is_file():
        head, head_meta = load_uncertainty(src, spec, model_weights_sha256=f32_sha)
    size_before = sum(f.stat().st_size for f in src.iterdir() if f.is_file())
    stacks = _check_stacks(spec, check, data) if check else None
    before = None if stacks is None else _outputs(model, spec, stacks)
    training = {**spec.training, "weights_storage": {
        "dtype": dtype, "rule": RULE, "float32_weights_sha256": origin,
        "stored": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "software_version": __version__,
    }}
    spec = spec.with_(training=training)
    save_model(model, spec, dest, weights_dtype=dtype)
    new_sha = _record(dest, METADATA_FILE)["weights_sha256"]
    if head is not None and head_meta is not None:
        head_storage = dict(head_meta.get("weights_storage") or {})
        meta = {k: v for k, v in head_meta.items() if k != "weights_storage"}
        meta["model_weights_sha256"] = new_sha
        meta["weights_storage"] = {
            "dtype": dtype, "rule": RULE,
            "float32_weights_sha256": head_storage.get("float32_weights_sha256",
                                                       head_meta["weights_sha256"]),
            "model_float32_weights_sha256": origin,
        }
        save_uncertainty(head, meta, dest, weights_dtype=dtype)
    stored, _ = load_model(dest)  # the hashes, the head and the tensors check out
    if head is not None and not _has_head(stored):
        raise RuntimeError(f"the variance head did not attach to {dest}")
    report: dict = {
        "src": str(src), "dest": str(dest), "dtype": dtype,
        "bytes_before": size_before,
        "bytes_after": sum(f.stat().st_size for f in dest.iterdir() if f.is_file()),
        "float32_weights_sha256": origin, "weights_sha256": new_sha,
    }
    if stacks is not None and before is not None:
        after = _outputs(stored, spec, stacks)
        paths = len(spec.outputs)
        report["check_stacks"] = "random" if data is None else f"{len(stacks)} of {data}"
        for name, part in (("prediction", slice(0, paths)), ("sigma", slice(paths, None))):
            d = np.abs(before[part] - after[part])
            if d.size:
                report[f"{name}_change_max_rad"] = float(d.max())
                report[f"{name}_change_mean_rad"] = float(d.mean())
    return report


def main(argv: list[str] | None = None) -> int:
    """Command line: ``ship_model.py SRC [DEST] [--dtype float16] [--check N]``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="model directory (model.json + model.safetensors)")
    p.add_argument("dest", type=Path, nargs="?", help="where to write it (default: in place)")
    p.add_argument("--dtype", default="float16", choices=WEIGHTS_DTYPES)
    p.add_argument("--check", type=int, default=64, metavar="N",
                   help="stacks to compare the predictions on (default 64; 0: none)")
    p.add_argument("--data", type=Path, default=None, metavar="STORE",
                   help="take those stacks from a dataset store (default: random 8-bit noise)")
    args = p.parse_args(argv)
    if args.check < 0:
        print(f"ship_model: error: --check must be >= 0, got {args.check}", file=sys.stderr)
        return 2
    if not (args.src / METADATA_FILE).is_file():
        print(f"ship_model: error: {args.src} is not a model directory (no {METADATA_FILE})",
              file=sys.stderr)
        return 2
    report = ship(args.src, args.dest or args.src, args.dtype, args.check, args.data)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
