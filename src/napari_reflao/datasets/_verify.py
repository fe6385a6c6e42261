"""Full verification of a dataset store, and the rebuilding of damaged array metadata.

:func:`open_store` and every read do the cheap checks (metadata against the attributes, one
``stat`` per chunk, decoding errors caught). :func:`verify_store` does the expensive one: it
decodes every counted chunk of both arrays and reports every problem, not just the first, as
plain data (``reflao check STORE``). The repair itself (re-rendering lost chunks from
``(seed, index)``) lives in ``_generate``, where the renderers are.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao._util import to_plain
from napari_reflao.datasets._chunks import (
    _chunk_file_problem,
    _chunk_key,
    _min_chunk_bytes,
    _settle_zarr,
)
from napari_reflao.datasets._errors import (
    _array_meta_error,
    _chunk_error,
    _one_line,
    _samples_text,
    repair_command,
)
from napari_reflao.datasets._format import (
    ARRAYS,
    _create_arrays,
    _open_array,
    _root_attrs,
    _zarr,
)
from napari_reflao.datasets._store import DatasetStore

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

__all__ = ["StoreProblem", "StoreReport", "verify_store"]

_EMPTY = np.uint64(2**64 - 1)  # a shard index entry of an inner chunk that was never written


@dataclass(frozen=True)
class StoreProblem:
    """One damaged file of a store.

    Attributes
    ----------
    key
        The file, relative to the store: a chunk (``"images/c/1/0/0/0"``) or an array's
        metadata (``"coefficients/zarr.json"``).
    problem
        What is wrong (``"is missing"``, ``"does not decode (RuntimeError: ...)"``...).
    chunk
        Chunk index along the samples, or ``None`` for metadata.
    samples
        Half-open range ``(start, stop)`` of the counted samples the chunk holds, or ``None``.
    """

    key: str
    problem: str
    chunk: int | None = None
    samples: tuple[int, int] | None = None

    @property
    def array(self) -> str:
        """``"images"`` or ``"coefficients"``."""
        return self.key.split("/", 1)[0]

    def __str__(self) -> str:
        where = "" if self.samples is None else f" ({_samples_text(self.samples)})"
        return f"{self.key}{where} {self.problem}"


@dataclass
class StoreReport:
    """What :func:`verify_store` found.

    Attributes
    ----------
    path
        The store.
    n_completed, n_target, chunk_size
        Counted samples, allocated samples, samples per chunk (from the attributes).
    n_chunks
        Counted chunks checked in each array.
    problems
        Every damaged file, metadata first, then chunks in order.
    elapsed_s
        Seconds the check took.
    labels_checked
        Whether every counted coefficient was compared with what ``(seed, index)`` gives.
    """

    path: Path
    n_completed: int
    n_target: int
    chunk_size: int
    n_chunks: int
    problems: list[StoreProblem] = field(default_factory=list)
    elapsed_s: float = 0.0
    labels_checked: bool = False

    @property
    def ok(self) -> bool:
        """True when nothing is damaged."""
        return not self.problems

    def bad_chunks(self, array: str | None = None) -> list[int]:
        """Sorted indices of the damaged chunks (of one array, or of either)."""
        return sorted({p.chunk for p in self.problems
                       if p.chunk is not None and array in (None, p.array)})

    @property
    def damaged_samples(self) -> int:
        """Number of counted samples in damaged chunks (of either array)."""
        return sum(
            min((k + 1) * self.chunk_size, self.n_completed) - k * self.chunk_size
            for k in self.bad_chunks()
        )

    def summary(self) -> str:
        """One line: the count of samples and chunks when all is well, else the damage."""
        if self.ok:
            labels = ", labels as (seed, index) gives" if self.labels_checked else ""
            return (
                f"{self.path}: {self.n_completed} samples in {self.n_chunks} chunks, all present "
                f"and decoding{labels} ({self.elapsed_s:.2f} s)"
            )
        files = len(self.problems)
        return (
            f"{self.path}: damaged, {files} file{'s' if files != 1 else ''} "
            f"({self.damaged_samples} of {self.n_completed} samples in damaged chunks): "
            f"{self.problems[0]}; run `{repair_command(self.path)}`"
        )

    def raise_if_damaged(self) -> None:
        """Raise ``CorruptStoreError`` for the first problem (listing the others)."""
        if self.ok:
            return
        first, more = self.problems[0], [p.key for p in self.problems[1:]]
        if first.samples is None:
            raise _array_meta_error(self.path, first.array, first.problem)
        raise _chunk_error(self.path, first.key, first.samples, first.problem, more)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON report (``reflao check --json``)."""
        plain: dict[str, Any] = to_plain({
            "path": str(self.path),
            "ok": self.ok,
            "n_completed": self.n_completed,
            "n_target": self.n_target,
            "chunk_size": self.chunk_size,
            "n_chunks": self.n_chunks,
            "damaged_samples": self.damaged_samples,
            "bad_chunks": self.bad_chunks(),
            "problems": [
                {"key": p.key, "array": p.array, "chunk": p.chunk,
                 "samples": None if p.samples is None else list(p.samples),
                 "problem": p.problem}
                for p in self.problems
            ],
            "elapsed_s": self.elapsed_s,
            "labels_checked": self.labels_checked,
            "repair": repair_command(self.path),
        })
        return plain


def verify_store(
    store: DatasetStore | str | Path,
    *,
    labels: bool = True,
    progress: Callable[[int, int], Any] | None = None,
) -> StoreReport:
    """Check a whole dataset store: every counted chunk present, decoding, well-formed.

    Parameters
    ----------
    store
        The store (its path, or an open store: it is re-read from disk).
    labels
        Also check every counted coefficient against the one ``(seed, index)`` gives
        (:func:`~napari_reflao.datasets.draw_modulations` with the store's kind, seed, scale,
        coupling, modes and draw): a chunk of labels from another store, or edited, is found.
        About 0.15 ms a sample on the shared 2-core machine (recipe draws; 0.25-0.45 ms for
        range draws), against about 0.5 ms a sample to decode the images.
    progress
        Called as ``progress(n_chunks_done, n_chunks)`` after each chunk.

    Returns
    -------
    StoreReport
        Every problem found: an array ``zarr.json`` missing, unreadable or contradicting the
        attributes (that array's chunks are then not checked); a chunk file missing or
        truncated; a chunk that does not decode, or decodes to the wrong shape or data type;
        an image shard with samples never written; coefficients that are not finite, or
        (``labels``) not those ``(seed, index)`` gives.

    Raises
    ------
    NotADatasetStoreError
        Not a napari-reflao dataset store.
    CorruptStoreError
        The root attributes are damaged: without ``n_completed`` and the layout there is
        nothing to check against.

    Notes
    -----
    Cost: reading and decoding all the data once, a chunk at a time (about as long as an
    epoch of :func:`iter_batches`: 2000 samples/s on the shared 2-core machine). What it cannot
    see: bytes changed inside a compressed image that still decode (the layout stores no
    checksum of the data, only of each shard's index).
    """
    t0 = time.perf_counter()
    path = store.path if isinstance(store, DatasetStore) else Path(store)
    attrs = _root_attrs(path)
    group = _zarr().open_group(path, mode="r", zarr_format=3)
    n, c = int(attrs["n_completed"]), int(attrs["chunk_size"])
    n_chunks = -(-n // c)
    report = StoreReport(path, n, int(attrs["n_target"]), c, n_chunks, labels_checked=labels)
    drawn = _label_drawer(attrs) if labels else None
    arrays: dict[str, Any] = {}
    for name in ARRAYS:
        array, problem = _open_array(path, group, name, attrs)
        if problem is not None:
            report.problems.append(StoreProblem(f"{name}/zarr.json", problem))
        else:
            arrays[name] = array
    for k in range(n_chunks):
        lo, hi = k * c, min(k * c + c, n)
        for name, array in arrays.items():
            key = _chunk_key(name, array, k)
            problem = _chunk_file_problem(path / key, name, c)
            if problem is None:
                problem = _decode_problem(name, array, path / key, lo, hi, attrs, drawn)
            if problem is not None:
                report.problems.append(StoreProblem(key, problem, k, (lo, hi)))
        if progress is not None:
            progress(k + 1, n_chunks)
    report.elapsed_s = time.perf_counter() - t0
    return report


def _label_drawer(attrs: Mapping[str, Any]) -> Callable[[int, int], np.ndarray]:
    """``drawn(lo, n)``: the float32 coefficients ``(n, 2, J)`` (radians) (seed, index) gives."""
    from napari_reflao.datasets._recipes import Draw, draw_modulations

    draw = Draw.from_plain(attrs.get("draw"))
    kind, seed, j = attrs["kind"], int(attrs["seed"]), int(attrs["n_modes"])
    scale, coupling = float(attrs["scale"]), float(attrs["coupling"])

    def drawn(lo: int, n: int) -> np.ndarray:
        c = draw_modulations(kind, seed, lo, n, j, scale, coupling, draw)
        return c.astype(np.float32)

    return drawn


LABELS_DIFFER = "holds labels that are not what (seed, index) gives"
"""The start of a coefficient chunk's problem when its labels were swapped or edited."""


def _decode_problem(
    name: str, array: Any, file: Path, lo: int, hi: int, attrs: Mapping[str, Any],
    drawn: Callable[[int, int], np.ndarray] | None = None,
) -> str | None:
    """Decode one chunk's counted samples; what is wrong with them (``None``: nothing).

    ``drawn``: check the coefficients against it (see :func:`_label_drawer`).
    """
    try:
        data = np.asarray(array[lo:hi])
    except (MemoryError, OSError):  # not the data's fault (e.g. a permission): as it is
        _settle_zarr()
        raise
    except Exception as exc:  # zstd, blosc, a shard index checksum, a wrong size...
        _settle_zarr()
        return f"does not decode ({_one_line(exc)})"
    per_sample = tuple(attrs["image_shape"]) if name == "images" else (2, attrs["n_modes"])
    dtype = np.uint8 if name == "images" else np.float32
    if data.shape != (hi - lo, *per_sample) or data.dtype != dtype:
        return f"decodes to {data.shape} {data.dtype}, not {(hi - lo, *per_sample)} {dtype}"
    if name == "coefficients":
        bad = np.flatnonzero(~np.isfinite(data).all(axis=(1, 2)))
        if bad.size:
            return f"holds NaN or inf coefficients (sample {lo + int(bad[0])} first)"
        if drawn is not None:
            want = drawn(lo, hi - lo)
            differ = np.flatnonzero((data != want).any(axis=(1, 2)))
            if differ.size:
                worst = float(np.abs(data.astype(np.float64) - want).max())
                return (
                    f"{LABELS_DIFFER} ({differ.size} of {hi - lo} samples, {lo + int(differ[0])} "
                    f"first, by up to {worst:.3g} rad): labels from another store, or edited"
                )
        return None
    # the shard's index decoded (its crc32c matched): an entry left empty is a sample never
    # written, which zarr would read back as zeros
    c = int(attrs["chunk_size"])
    with file.open("rb") as f:
        f.seek(-_min_chunk_bytes("images", c), os.SEEK_END)
        index = np.frombuffer(f.read(16 * c), dtype="<u8").reshape(c, 2)
    empty = np.flatnonzero(index[: hi - lo, 0] == _EMPTY)
    if empty.size:
        return (
            f"lacks {empty.size} of its samples (sample {lo + int(empty[0])} first: never "
            "written, it would read as zeros)"
        )
    return None


def rewrite_array_metadata(path: Path, attrs: Mapping[str, Any], name: str) -> None:
    """Replace an array's ``zarr.json`` by the one :func:`create_store` writes for ``attrs``.

    The document depends only on the attributes (``n_target``, ``image_shape``,
    ``chunk_size``, ``n_modes``) and the layout of format version 1, so it is rebuilt exactly;
    the chunks are not touched. Written to a temporary file and renamed into place.
    """
    from zarr.storage import MemoryStore

    docs: dict[str, Any] = {}
    group = _zarr().open_group(MemoryStore(docs), mode="w", zarr_format=3)
    shape = tuple(int(s) for s in attrs["image_shape"])
    _create_arrays(group, int(attrs["n_target"]), shape, int(attrs["chunk_size"]),
                   int(attrs["n_modes"]))
    target = path / name / "zarr.json"
    target.parent.mkdir(exist_ok=True)
    tmp = target.with_name(f"zarr.json.repair-{os.getpid()}")
    tmp.write_bytes(docs[f"{name}/zarr.json"].to_bytes())
    os.replace(tmp, target)


def damaged_array_metadata(path: Path, attrs: Mapping[str, Any]) -> list[str]:
    """Names of the arrays whose ``zarr.json`` is missing, unreadable or contradicts ``attrs``."""
    group = _zarr().open_group(path, mode="r", zarr_format=3)
    return [name for name in ARRAYS if _open_array(path, group, name, attrs)[1] is not None]
