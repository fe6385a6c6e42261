"""What makes a directory a dataset store: the format, its attributes and its two arrays.

The root ``zarr.json`` carries the attributes that describe the dataset (format and version,
kind, recipe, seed, modes, image shape, chunk size, counts, history); the arrays' own
``zarr.json`` must agree with them. Everything here reads metadata only (no chunk), and says
what is wrong in the words of :mod:`~napari_reflao.datasets._errors`.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, TypeGuard

import numpy as np

from napari_reflao import __version__
from napari_reflao.datasets._errors import (
    NotADatasetStoreError,
    _one_line,
    _root_error,
)

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    from napari_reflao.datasets._errors import CorruptStoreError

__all__ = [
    "ARRAYS",
    "DEFAULT_CHUNK_SIZE",
    "FORMAT_VERSION",
    "RECIPE",
    "STORE_FORMAT",
    "first_difference",
    "lookup",
]

STORE_FORMAT = "napari-reflao/focus-stack-dataset"
"""Value of the ``format`` attribute that marks a store as ours."""

FORMAT_VERSION = 1
"""Layout version written into ``format_version``; readers refuse newer versions."""

DEFAULT_CHUNK_SIZE = 128
"""Samples per chunk (one atomic append; 14 MB of 3 x 192 x 192 images before compression)."""

RECIPE = "harmonic 1.5*pi/n over Z2..ZJ, shuffled, random signs (napari_reflao.datasets)"
"""Description of the modulation recipe written into the ``recipe`` attribute."""

ARRAYS = ("images", "coefficients")
"""The store's arrays, in the order a chunk is written."""


def first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """Dotted name of the first place where two plain-JSON values differ (``None`` if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}.{key}" if prefix else key
            if key not in a or key not in b:
                return name
            diff = first_difference(a[key], b[key], name)
            if diff is not None:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = first_difference(x, y, f"{prefix}[{k}]")
            if diff is not None:
                return diff
        return None
    return None if a == b else (prefix or "<value>")


def lookup(tree: Any, dotted: str) -> Any:
    """Value at a dotted name produced by :func:`first_difference` (``None`` if absent)."""
    node = tree
    for part in dotted.replace("[", ".[").split("."):
        if not part:
            continue
        try:
            node = node[int(part[1:-1])] if part.startswith("[") else node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _zarr() -> Any:
    import zarr

    return zarr


def _image_codecs() -> list[Any]:
    from zarr.codecs import BloscCodec

    # lz4 + bit shuffle: 3.3x on noisy 8-bit stacks and the fastest of the codecs we measured
    # (docs/datasets.md); bit shuffle separates the mostly-zero high bits of dim pixels.
    return [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle", typesize=1)]


def _coefficient_codecs() -> list[Any]:
    from zarr.codecs import ZstdCodec

    return [ZstdCodec(level=3)]


def _create_arrays(
    group: Any, n: int, shape: tuple[int, ...], chunk_size: int, n_modes: int
) -> None:
    """The two arrays of a store (also how a damaged array ``zarr.json`` is rebuilt)."""
    group.create_array(
        "images",
        shape=(n, *shape),
        chunks=(1, *shape),
        shards=(chunk_size, *shape),
        dtype="uint8",
        fill_value=0,
        compressors=_image_codecs(),
        dimension_names=("sample", "plane", "y", "x"),
    )
    group.create_array(
        "coefficients",
        shape=(n, 2, n_modes),
        chunks=(chunk_size, 2, n_modes),
        dtype="float32",
        fill_value=0.0,
        compressors=_coefficient_codecs(),
        dimension_names=("sample", "path", "mode"),
    )


def _looks_like_our_store(path: Path) -> bool:
    meta = path / "zarr.json"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    return isinstance(attrs, dict) and attrs.get("format") == STORE_FORMAT

# ----------------------------------------------------------------------------- validation
def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)  # JSON has no other integers


def _json_error(exc: ValueError) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"is not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})"
    return f"is not valid JSON ({_one_line(exc, 80)})"


def _read_json(file: Path) -> Any:
    """Parsed JSON of ``file``; ``FileNotFoundError`` or ``ValueError`` (with a message)."""
    text = file.read_bytes()
    try:
        return json.loads(text)
    except ValueError as exc:  # JSONDecodeError, and UnicodeDecodeError for binary junk
        raise ValueError(_json_error(exc)) from exc


def _root_attrs(path: Path) -> dict[str, Any]:
    """The validated attributes of the store at ``path``.

    A directory that holds our arrays but whose ``zarr.json`` is lost or unreadable is a
    damaged store (:class:`CorruptStoreError`); anything else that is not ours is
    :class:`NotADatasetStoreError`, as before.
    """
    if not path.exists():
        hint = _leftover_hint(path)
        raise NotADatasetStoreError(f"dataset store {path} does not exist{hint}")
    ours_inside = any((path / name / "zarr.json").is_file() for name in ARRAYS)
    not_ours = NotADatasetStoreError(
        f"{path} is not a napari-reflao dataset store (no zarr v3 group with "
        f"format={STORE_FORMAT!r})"
    )
    try:
        doc = _read_json(path / "zarr.json")
    except (FileNotFoundError, NotADirectoryError):
        if ours_inside:
            problem = "its zarr.json (the dataset's description) is missing"
            raise _root_error(path, problem) from None
        raise not_ours from None
    except ValueError as exc:
        if ours_inside:
            raise _root_error(path, f"its zarr.json {exc}") from None
        raise not_ours from None
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    if not isinstance(attrs, dict) or attrs.get("format") != STORE_FORMAT:
        raise not_ours
    version = attrs.get("format_version")
    if not _is_int(version) or version > FORMAT_VERSION:
        raise NotADatasetStoreError(
            f"{path} has store format version {version!r}; this napari-reflao "
            f"({__version__}) reads versions up to {FORMAT_VERSION}"
        )
    _check_attrs(path, attrs)
    return attrs


def _check_attrs(path: Path, attrs: dict[str, Any]) -> None:
    """Raise :class:`CorruptStoreError` naming the first attribute of the wrong type or range."""
    from napari_reflao.datasets._recipes import DATASET_KINDS

    def bad(name: str, expected: str) -> CorruptStoreError:
        if name not in attrs:
            return _root_error(path, f"its attribute {name} is missing ({expected})")
        shown = repr(attrs[name])
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        return _root_error(path, f"its attribute {name} is {shown}, {expected}")

    ints = (("n_modes", 2), ("chunk_size", 1), ("n_target", 1), ("n_completed", 0), ("seed", 0))
    for name, low in ints:
        v = attrs.get(name)
        if not _is_int(v) or v < low:
            raise bad(name, f"expected an integer >= {low}")
    if attrs["n_completed"] > attrs["n_target"]:
        raise bad("n_completed", f"beyond n_target ({attrs['n_target']}, the samples it holds)")
    if attrs.get("kind") not in DATASET_KINDS:
        raise bad("kind", f"expected one of {', '.join(DATASET_KINDS)}")
    shape = attrs.get("image_shape")
    if not (isinstance(shape, list) and len(shape) == 3 and all(_is_int(s) and s >= 1
                                                                 for s in shape)):
        raise bad("image_shape", "expected [P, M, M]: three positive integers")
    for name in ("scale", "coupling"):
        v = attrs.get(name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
            raise bad(name, "expected a finite number")
    if not isinstance(attrs.get("history", []), list):
        raise bad("history", "expected a list of events")
    if attrs.get("draw") is not None:
        from napari_reflao.datasets._recipes import Draw

        try:
            Draw.from_plain(attrs["draw"])
        except (TypeError, ValueError):
            raise bad("draw", "expected a strength and spectrum draw (Draw.to_plain)") from None


def _array_problems(path: Path, name: str, array: Any, attrs: Mapping[str, Any]) -> str | None:
    """What is wrong with an opened array's metadata, given the attributes (``None``: nothing).

    The leading size may exceed ``n_target``: a process killed while growing a store resizes
    the arrays before it raises ``n_target`` (the extra samples are never counted).
    """
    n, c, j = attrs["n_target"], attrs["chunk_size"], attrs["n_modes"]
    per_sample = tuple(attrs["image_shape"]) if name == "images" else (2, j)
    dtype = "uint8" if name == "images" else "float32"
    shape = tuple(int(s) for s in array.shape)
    if len(shape) != 1 + len(per_sample) or shape[1:] != per_sample or shape[0] < n:
        return (
            f"declares shape {list(shape)}, but the attributes (n_target {n}, "
            f"{'image_shape' if name == 'images' else 'n_modes'} "
            f"{list(per_sample) if name == 'images' else j}) need [{n}, "
            f"{', '.join(map(str, per_sample))}]"
        )
    if str(array.dtype) != dtype:
        return f"declares data_type {str(array.dtype)!r}, but the store's {name} are {dtype}"
    if name == "images":
        grid = array.shards
        inner = tuple(int(s) for s in array.chunks)
        if grid is None or inner != (1, *per_sample):
            return (
                f"declares chunks {list(inner)}, but the store's images are sharded with one "
                f"inner chunk [1, {', '.join(map(str, per_sample))}] per sample"
            )
        from zarr.codecs import ShardingCodec

        codec = array.metadata.codecs[0]
        if not isinstance(codec, ShardingCodec) or codec.index_location.value != "end":
            return "declares another sharding layout (the store's index is at the end of a shard)"
    else:
        grid = array.chunks
    grid = tuple(int(s) for s in grid)
    if grid != (c, *per_sample):
        return (
            f"declares chunks of {grid[0]} samples {list(grid)}, but the attribute chunk_size "
            f"is {c}"
        )
    return None


def _open_array(
    path: Path, group: Any, name: str, attrs: Mapping[str, Any]
) -> tuple[Any, str | None]:
    """``(array, None)``, or ``(None, problem)`` for an array ``zarr.json`` that is damaged."""
    try:
        doc = _read_json(path / name / "zarr.json")
    except (FileNotFoundError, NotADirectoryError):
        return None, "is missing"
    except ValueError as exc:
        return None, str(exc)
    if not isinstance(doc, dict) or doc.get("node_type") != "array":
        return None, "does not describe a zarr array"
    try:
        array = group[name]
    except Exception as exc:  # whatever zarr makes of an edited document: say what it said
        return None, f"cannot be read by zarr ({_one_line(exc, 100)})"
    return array, _array_problems(path, name, array, attrs)


def _leftover_hint(path: Path) -> str:
    """Hint at the copies an interrupted overwrite can leave beside ``path`` (see _generate)."""
    try:
        found = sorted(path.parent.glob(f".{path.name}.old-*")) + sorted(
            path.parent.glob(f".{path.name}.new-*")
        )
    except OSError:
        return ""
    if not found:
        return ""
    return (
        f" (an interrupted --overwrite left {', '.join(str(f) for f in found[:2])}: rename the "
        "one you want back to this path)"
    )
