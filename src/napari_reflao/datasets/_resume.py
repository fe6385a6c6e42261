"""Continuing a store: resume, repair of damaged chunks, and the swap of an overwrite.

A resume must be made the same way as the store (every identity attribute matches) and only
grows it. A repair re-renders exactly the damaged chunks from ``(seed, index)``. An overwrite
grows its new store beside the old one and swaps it in (two renames) once its first chunk is
counted: until then the old store is untouched.
"""

from __future__ import annotations

import os
import shutil
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao import __version__
from napari_reflao._util import to_plain
from napari_reflao.datasets._format import (
    ARRAYS,
    RECIPE,
    _looks_like_our_store,
    _now,
    _root_attrs,
    first_difference,
    lookup,
)
from napari_reflao.datasets._store import _open, open_store
from napari_reflao.datasets._verify import (
    LABELS_DIFFER,
    damaged_array_metadata,
    rewrite_array_metadata,
    verify_store,
)

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

    from napari_reflao.datasets._render import _Source
    from napari_reflao.datasets._request import _Request
    from napari_reflao.datasets._run import GenerationReport
    from napari_reflao.datasets._store import DatasetStore

# attributes that must agree between a store and a request to resume it
_IDENTITY = (
    "kind",
    "recipe",
    "scale",
    "coupling",
    "draw",
    "seed",
    "n_modes",
    "image_shape",
    "backend",
    "optics",
    "camera",
    "sample",
    "config_sha256",
    "noise",
)


def _check_resume(path: Path, attrs: dict[str, Any], wanted: dict[str, Any]) -> None:
    have = {k: attrs.get(k) for k in _IDENTITY}
    name = first_difference(have, to_plain(wanted))
    if name is not None:
        raise ValueError(
            f"cannot resume {path}: its {name} is {lookup(have, name)!r} but "
            f"{lookup(to_plain(wanted), name)!r} was asked (a resumed dataset must be made the "
            "same way); pass overwrite=True to start a new dataset there"
        )


def open_to_resume(
    path: Path, request: _Request, source: _Source, *, repair_only: bool
) -> tuple[DatasetStore, list[str]]:
    """The store at ``path`` opened to continue ``request``, and the array metadata rebuilt.

    Checked to be made the same way before anything is written (a repair included); then grown
    to ``request.n_samples``.
    """
    if not _looks_like_our_store(path) and not _looks_damaged(path):
        raise ValueError(f"cannot resume {path}: it is not a napari-reflao dataset store")
    attrs = _root_attrs(path)  # damaged attributes: CorruptStoreError, nothing to resume
    metadata = source.metadata
    wanted = {
        "kind": request.kind,
        "recipe": RECIPE,
        "scale": float(request.scale),
        "coupling": float(request.coupling),
        "draw": (None if request.draw is None or request.draw.is_recipe
                 else request.draw.to_plain()),
        "seed": int(request.seed),
        "n_modes": request.n_modes,
        "image_shape": (attrs["image_shape"] if source.image_shape is None
                        else list(source.image_shape)),
        **{k: metadata[k] for k in ("backend", "optics", "camera", "sample", "config_sha256")},
        "noise": metadata.get("noise"),
    }
    _check_resume(path, attrs, wanted)
    chunk_size = request.chunk_size
    if chunk_size is not None and chunk_size != attrs["chunk_size"]:
        raise ValueError(
            f"cannot resume {path}: its chunk_size is {attrs['chunk_size']} but {chunk_size} "
            "was asked"
        )
    repaired_metadata: list[str] = []
    if request.repair:
        # array metadata depends only on the attributes: rebuild what was damaged, then
        # the chunks can be checked (and re-rendered by repair_chunks)
        repaired_metadata = damaged_array_metadata(path, attrs)
        for name in repaired_metadata:
            rewrite_array_metadata(path, attrs, name)
        store = _open(path, writable=True)
    else:
        store = open_store(path, writable=True)  # a lost chunk: CorruptStoreError
    store._grow(request.n_samples)
    if not repair_only:  # a repair alone records its own event
        event = {"event": "resumed", "time": _now(), "version": __version__,
                 "n_completed": len(store), "n_target": request.n_samples}
        store._set_attrs(history=[*store.attrs.get("history", []), event])
    return store, repaired_metadata


    return path.is_dir() and any((path / name / "zarr.json").is_file() for name in ARRAYS)


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _looks_damaged(path: Path) -> bool:
    """A directory with our arrays but an unreadable root (resume then names the damage)."""
    return path.is_dir() and any((path / name / "zarr.json").is_file() for name in ARRAYS)


# ----------------------------------------------------------------------------- overwrite
def _beside(path: Path, tag: str, pid: int | None = None) -> Path:
    """A hidden sibling of ``path`` (same directory, so a rename is atomic on POSIX)."""
    return path.parent / f".{path.name}.{tag}-{os.getpid() if pid is None else pid}"


def _remove_stale_beside(path: Path) -> None:
    """Remove new-store siblings left by overwrites that were killed before their swap.

    Only a dataset store (or an empty directory) whose process is gone is removed: its old
    store was never touched, so nothing is lost.
    """
    for other in path.parent.glob(f".{path.name}.new-*"):
        try:
            pid = int(other.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid != os.getpid() and _process_alive(pid):
            continue
        if _is_empty_dir(other) or _looks_like_our_store(other):
            shutil.rmtree(other, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but not ours to signal
        return True
    return True


def _swap(new: Path, path: Path) -> None:
    """Replace the store at ``path`` by the one at ``new``; the old one is then deleted.

    Two renames in one directory: a process killed between them (microseconds) leaves the old
    store at ``.<name>.old-<pid>`` and the new one at ``.<name>.new-<pid>``, both whole.
    """
    aside = _beside(path, "old")
    os.rename(path, aside)
    os.rename(new, path)
    shutil.rmtree(aside, ignore_errors=True)


# ----------------------------------------------------------------------------- repair
def repair_chunks(
    store: DatasetStore,
    render: Callable[[int, np.ndarray, tuple[int, ...]], np.ndarray],
    request: _Request,
    report: GenerationReport,
) -> None:
    """Re-render every damaged counted chunk from ``(seed, index)``; leave the others alone.

    Only the damaged array of a chunk is rewritten. When a chunk's images are damaged but its
    coefficients are not, the coefficients drawn now must equal the stored ones (else this
    version draws differently and the repair would not reproduce the samples: refused).
    """
    check = verify_store(store)
    meta = [p for p in check.problems if p.chunk is None]
    if meta:  # rebuilt before opening; one left means it cannot be rebuilt
        check.raise_if_damaged()
    relabel = {p.chunk for p in check.problems if p.problem.startswith(LABELS_DIFFER)}
    if len(relabel) > 1 and len(relabel) == check.n_chunks:
        # one chunk from another store is damage; every chunk at odds with (seed, index) is a
        # store drawn by another version: its images show its own labels, so rewriting them
        # would make every sample wrong
        raise ValueError(
            f"cannot repair {store.path}: the labels of every chunk differ from what (seed, "
            f"index) gives in this napari-reflao ({__version__}); it was drawn by a version that "
            "draws differently, so its images match its own labels: nothing was changed"
        )
    c = store.chunk_size
    for k in check.bad_chunks():
        lo = k * c
        hi = min(lo + c, store.n_target)  # the whole chunk, counted or not: one file each
        counted_hi = min(hi, len(store))
        coeffs = request.coefficients(lo, hi - lo)
        images = None
        if k in check.bad_chunks("images"):
            if k not in check.bad_chunks("coefficients"):
                stored = store.read_coefficients(lo, counted_hi)
                if not np.array_equal(stored, coeffs[: counted_hi - lo]):
                    raise ValueError(
                        f"cannot repair {store.path}: the stored coefficients of samples "
                        f"{lo}-{counted_hi - 1} are not what (seed, index) gives in this "
                        f"napari-reflao ({__version__}), so their images cannot be re-rendered"
                    )
            images = render(lo, coeffs, store.image_shape)
        bad_coefficients = k in check.bad_chunks("coefficients")
        store._rewrite_chunk(k, images, coeffs if bad_coefficients else None)
        report.repaired_chunks.append(k)
        if images is None:
            report.relabelled_chunks.append(k)
        report.n_repaired += counted_hi - lo
    for k in report.repaired_chunks:  # each decodes now, or the error names it
        store.read(*store.chunk_samples(k))
    if report.repaired_chunks or report.repaired_metadata:
        event = {"event": "repaired", "time": _now(), "version": __version__,
                 "chunks": list(report.repaired_chunks),
                 "metadata": list(report.repaired_metadata)}
        store._set_attrs(history=[*store.attrs.get("history", []), event])
