"""Dataset storage: one zarr v3 store of focus stacks and the coefficients that made them.

Layout (``shared/DESIGN.md`` section 5, details in ``docs/datasets.md``)::

    <path>/                     zarr v3 group; its attributes describe the dataset
      images        (N, P, M, M) uint8      camera planes of each sample, counts
      coefficients  (N, 2, J)    float32    row 0 excitation, row 1 detection, radians

Both arrays are pre-allocated to ``n_target`` samples and chunked along ``N`` in chunks of
``chunk_size`` samples. ``images`` is *sharded*: one shard (one file) holds a whole chunk, written
in one atomic file write, and inside it every sample is its own compressed inner chunk, so a
single sample is read without decompressing its neighbours. ``coefficients`` uses plain chunks of
the same length.

Appends are atomic per chunk: :meth:`DatasetStore.append` writes the chunk's images, then its
coefficients, and only then raises the ``n_completed`` attribute. Every reader stops at
``n_completed``; a chunk torn by a killed process (files half-written, or written but not yet
counted) is invisible, and a resumed generation rewrites it.

Lost data never reads back silently. zarr returns the fill value for a chunk that is not there,
so :func:`open_store` validates the metadata against the attributes and checks that the file of
every counted chunk exists (one ``stat`` per chunk and array), every read re-checks the files it
touches and turns a chunk that does not decode into :class:`CorruptStoreError`, naming the
chunk, its samples and the repair (``docs/datasets.md``, "Verification and repair").
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao import __version__
from napari_reflao._util import to_plain
from napari_reflao.datasets._chunks import (
    _chunk_file_problem,
    _chunk_key_template,
    _settle_zarr,
)
from napari_reflao.datasets._errors import (
    CorruptStoreError,
    StoreExistsError,
    _array_meta_error,
    _chunk_error,
    _one_line,
)
from napari_reflao.datasets._format import (
    ARRAYS,
    DEFAULT_CHUNK_SIZE,
    FORMAT_VERSION,
    RECIPE,
    STORE_FORMAT,
    _create_arrays,
    _looks_like_our_store,
    _now,
    _open_array,
    _root_attrs,
    _zarr,
)

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

__all__ = [
    "DatasetStore",
    "check_target",
    "create_store",
    "open_store",
]


class DatasetStore:
    """An open dataset store: read samples, or (opened writable) append chunks.

    Use :func:`open_store` or :func:`create_store`; do not construct directly.

    Attributes
    ----------
    path
        Directory of the store.
    writable
        Whether :meth:`append` is allowed.
    """

    def __init__(
        self, group: Any, path: Path, writable: bool, arrays: Sequence[Any] | None = None
    ) -> None:
        self._group = group
        self.path = path
        self.writable = writable
        images, coefficients = arrays if arrays is not None else (group[n] for n in ARRAYS)
        # write every chunk, even one equal to the fill value (an all-black stack): a counted
        # chunk then always has its file, so a missing file always means lost data
        config = {"write_empty_chunks": True}
        self._images = images.with_config(config)
        self._coefficients = coefficients.with_config(config)
        self._key_templates = {name: _chunk_key_template(name, a)
                               for name, a in zip(ARRAYS, (images, coefficients), strict=True)}
        self._attrs: dict[str, Any] = dict(group.attrs)

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict[str, Any]:
        """A copy of the store's attributes (plain JSON), as of opening or the last append."""
        copy: dict[str, Any] = json.loads(json.dumps(self._attrs))
        return copy

    def __len__(self) -> int:
        """Number of completed samples (``n_completed``): the samples a reader sees."""
        return int(self._attrs["n_completed"])

    @property
    def n_target(self) -> int:
        """Number of samples the store is allocated for."""
        return int(self._attrs["n_target"])

    @property
    def chunk_size(self) -> int:
        """Samples per chunk (one atomic append)."""
        return int(self._attrs["chunk_size"])

    @property
    def n_modes(self) -> int:
        """Zernike modes per path ``J`` (``Z_1 .. Z_J``)."""
        return int(self._attrs["n_modes"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """Shape ``(P, M, M)`` of one focus stack (planes, pixels, pixels)."""
        p, m1, m2 = self._attrs["image_shape"]
        return int(p), int(m1), int(m2)

    @property
    def kind(self) -> str:
        """Dataset kind (see :data:`napari_reflao.datasets.DATASET_KINDS`)."""
        return str(self._attrs["kind"])

    @property
    def draw(self) -> Any:
        """How the samples' strength and spectrum were drawn (a ``Draw``).

        The recipe for a store without a ``draw`` attribute (every store made before draws).
        """
        from napari_reflao.datasets._recipes import Draw

        return Draw.from_plain(self._attrs.get("draw"))

    @property
    def is_complete(self) -> bool:
        """True when every allocated sample has been written."""
        return len(self) >= self.n_target

    def __repr__(self) -> str:
        return (
            f"DatasetStore({str(self.path)!r}, kind={self.kind!r}, "
            f"n_completed={len(self)}, n_target={self.n_target})"
        )

    # ------------------------------------------------------------------ chunks
    def _array(self, name: str) -> Any:
        return self._images if name == "images" else self._coefficients

    def chunk_key(self, name: str, k: int) -> str:
        """Key of chunk ``k`` of array ``name`` relative to the store (``images/c/1/0/0/0``)."""
        return self._key_templates[name].format(k)

    def chunk_samples(self, k: int) -> tuple[int, int]:
        """Half-open range of the *counted* samples chunk ``k`` holds."""
        lo = k * self.chunk_size
        return lo, min(lo + self.chunk_size, len(self))

    @property
    def n_counted_chunks(self) -> int:
        """Chunks holding counted samples (the last one may be partly counted)."""
        return -(-len(self) // self.chunk_size)

    def _chunk_problems(
        self, chunks: range, names: Sequence[str] = ARRAYS
    ) -> list[tuple[str, int, str]]:
        """``(key, chunk, problem)`` of every missing or truncated chunk file (stats only)."""
        found = []
        root = f"{self.path}{os.sep}"
        for name in names:
            template = self._key_templates[name]
            for k in chunks:
                key = template.format(k)
                problem = _chunk_file_problem(root + key, name, self.chunk_size)
                if problem is not None:
                    found.append((key, k, problem))
        found.sort(key=lambda f: f[1])  # in sample order, images before coefficients
        return found

    def _require_chunks(self, chunks: range, names: Sequence[str] = ARRAYS) -> None:
        """Raise :class:`CorruptStoreError` unless every file of ``chunks`` is there."""
        found = self._chunk_problems(chunks, names)
        if found:
            key, k, problem = found[0]
            more = [f[0] for f in found[1:]]
            raise _chunk_error(self.path, key, self.chunk_samples(k), problem, more)

    def _get(self, name: str, lo: int, hi: int, index: int | None = None) -> np.ndarray:
        """Samples ``lo .. hi - 1`` (or just ``index``) of an array, checked.

        One ``stat`` per chunk touched (a file deleted since opening is not read back as the
        fill value); a chunk that does not decode becomes :class:`CorruptStoreError`.
        """
        c = self.chunk_size
        chunks = range(lo // c, -(-hi // c))
        self._require_chunks(chunks, (name,))
        array = self._array(name)
        try:
            return np.asarray(array[index] if index is not None else array[lo:hi])
        except (MemoryError, OSError):  # not the data's fault (e.g. a permission): as it is
            _settle_zarr()
            raise
        except Exception as exc:  # zstd, blosc, a shard index checksum, a wrong size...
            _settle_zarr()
            error = self._locate(name, chunks, exc)
            if error is None:
                raise
            raise error from exc

    def _locate(self, name: str, chunks: range, exc: Exception) -> CorruptStoreError | None:
        """The error for a failed read of ``chunks``: read each alone to find the bad one.

        ``None`` when, read alone, none fails (then the failure was not one chunk's data).
        """
        if len(chunks) == 1:
            bad, cause = chunks[0], exc
        else:
            array = self._array(name)
            for k in chunks:
                lo, hi = self.chunk_samples(k)
                try:
                    np.asarray(array[lo:hi])
                except (MemoryError, OSError):
                    raise
                except Exception as probe:  # the first chunk that fails on its own
                    _settle_zarr()
                    bad, cause = k, probe
                    break
            else:
                return None
        key = self.chunk_key(name, bad)
        return _chunk_error(
            self.path, key, self.chunk_samples(bad), f"does not decode ({_one_line(cause)})"
        )

    # ------------------------------------------------------------------ reading
    def _range(self, start: int | None, stop: int | None) -> tuple[int, int]:
        n = len(self)
        lo = 0 if start is None else int(start)
        hi = n if stop is None else int(stop)
        if not (0 <= lo <= hi <= n):
            raise ValueError(
                f"sample range [{start}, {stop}) is outside the {n} completed samples of "
                f"{self.path}"
            )
        return lo, hi

    def read(
        self, start: int | None = None, stop: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``start .. stop - 1`` (default: all completed samples).

        Parameters
        ----------
        start, stop
            Sample range, ``0 <= start <= stop <= len(store)``.

        Returns
        -------
        images : ndarray, (n, P, M, M) uint8
            Camera counts.
        coefficients : ndarray, (n, 2, J) float32
            Excitation (row 0) and detection (row 1) SLM coefficients, radians.

        Raises
        ------
        CorruptStoreError
            A chunk of the range is missing or does not decode (naming it and its samples).
        """
        lo, hi = self._range(start, stop)
        return self._get("images", lo, hi), self._get("coefficients", lo, hi)

    def read_coefficients(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Coefficients ``(n, 2, J)`` float32 (radians) of samples ``start .. stop - 1``.

        Raises :class:`CorruptStoreError` for a chunk that is missing or does not decode.
        """
        lo, hi = self._range(start, stop)
        return self._get("coefficients", lo, hi)

    def read_image(self, index: int) -> np.ndarray:
        """Focus stack ``(P, M, M)`` uint8 of one sample (reads only that sample's bytes).

        Raises :class:`CorruptStoreError` for a chunk that is missing or does not decode.
        """
        i = int(index)
        if not 0 <= i < len(self):
            raise IndexError(f"sample {index} is outside the {len(self)} completed samples")
        return self._get("images", i, i + 1, index=i)

    # ------------------------------------------------------------------ writing
    @property
    def next_chunk_start(self) -> int:
        """First sample of the chunk the next :meth:`append` writes.

        The chunk holding sample ``n_completed``: when a finished store has grown, its former
        last (partial) chunk is rewritten whole.
        """
        return (len(self) // self.chunk_size) * self.chunk_size

    def append(self, images: np.ndarray, coefficients: np.ndarray) -> int:
        """Write the next chunk, then count it; returns the new ``n_completed``.

        Parameters
        ----------
        images
            ``(n, P, M, M)`` uint8 camera counts.
        coefficients
            ``(n, 2, J)`` coefficients in radians (stored as float32).

        Notes
        -----
        ``n`` must fill the chunk starting at :attr:`next_chunk_start` (``chunk_size``
        samples, fewer only for the last chunk of the store). Images are written first, then
        coefficients, then ``n_completed``: a process killed on the way leaves the chunk
        uncounted, never half-counted.
        """
        if not self.writable:
            raise ValueError(f"{self.path} was opened read-only")
        start = self.next_chunk_start
        expected = min(self.chunk_size, self.n_target - start)
        if self.is_complete:
            raise ValueError(
                f"{self.path} is complete ({self.n_target} samples); nothing to append"
            )
        images = np.asarray(images)
        coefficients = np.asarray(coefficients)
        if images.dtype != np.uint8 or images.shape != (expected, *self.image_shape):
            raise ValueError(
                f"append expects images of shape {(expected, *self.image_shape)} uint8 "
                f"(chunk at sample {start}), got {images.shape} {images.dtype}"
            )
        if coefficients.shape != (expected, 2, self.n_modes):
            raise ValueError(
                f"append expects coefficients of shape {(expected, 2, self.n_modes)}, "
                f"got {coefficients.shape}"
            )
        if not np.all(np.isfinite(coefficients)):
            raise ValueError("coefficients contain NaN or inf")
        stop = start + expected
        if start >= len(self):
            # files of an uncounted chunk are leftovers of a killed run: never merge with them
            # (zarr reads an existing shard to update part of it, and a torn one fails)
            self._delete_chunk_files(start // self.chunk_size)
        self._write(start, stop, images, coefficients.astype(np.float32))
        self._set_attrs(n_completed=stop)
        return stop

    def _write(
        self, start: int, stop: int, images: np.ndarray | None, coefficients: np.ndarray | None
    ) -> None:
        import zarr

        # encode a shard's per-sample inner chunks in one batch, not one task each: a third
        # less CPU per append (docs/datasets.md)
        with zarr.config.set({"codec_pipeline.batch_size": max(self.chunk_size, 1)}):
            if images is not None:
                self._images[start:stop] = images
            if coefficients is not None:
                self._coefficients[start:stop] = coefficients

    def _delete_chunk_files(self, k: int, names: Sequence[str] = ARRAYS) -> None:
        for name in names:
            try:
                (self.path / self.chunk_key(name, k)).unlink()
            except FileNotFoundError:
                pass

    def _rewrite_chunk(
        self, k: int, images: np.ndarray | None, coefficients: np.ndarray | None
    ) -> None:
        """Replace chunk ``k`` of the arrays given (repair); ``n_completed`` is unchanged.

        The chunk is written whole (samples ``k * chunk_size`` up to the chunk's or the array's
        end, counted or not). The damaged files are deleted first: zarr would otherwise read an
        edge shard to merge into it. Killed in between, the chunk is missing: still detected.
        """
        if not self.writable:
            raise ValueError(f"{self.path} was opened read-only")
        lo = k * self.chunk_size
        hi = min(lo + self.chunk_size, self.n_target)
        shape = (hi - lo, *self.image_shape)
        if images is not None and (images.dtype != np.uint8 or images.shape != shape):
            raise ValueError(f"chunk {k} needs images of shape {shape} uint8")
        if coefficients is not None:
            want = (hi - lo, 2, self.n_modes)
            if coefficients.shape != want:
                raise ValueError(f"chunk {k} needs coefficients of shape {want}")
            coefficients = coefficients.astype(np.float32)
        names = [name for name, a in zip(ARRAYS, (images, coefficients), strict=True)
                 if a is not None]
        self._delete_chunk_files(k, names)
        self._write(lo, hi, images, coefficients)

    def _set_attrs(self, **changes: Any) -> None:
        changes = to_plain(changes)
        self._group.attrs.update(changes)
        self._attrs.update(changes)

    def _grow(self, n_target: int) -> None:
        """Allocate more samples (arrays first, then the attribute)."""
        if n_target < self.n_target:
            raise ValueError(
                f"{self.path} holds a dataset of {self.n_target} samples; a dataset can only "
                f"grow (asked for {n_target})"
            )
        if n_target > self.n_target:
            p, m1, m2 = self.image_shape
            self._images.resize((n_target, p, m1, m2))
            self._coefficients.resize((n_target, 2, self.n_modes))
            self._set_attrs(n_target=n_target)


def check_target(path: str | Path, *, overwrite: bool) -> bool:
    """Check that a new store may be created at ``path``.

    Returns
    -------
    bool
        True when an existing store is there and must be deleted first (``overwrite``).

    Raises
    ------
    StoreExistsError
        Something other than an empty directory is at ``path`` and ``overwrite`` is false, or
        it is not a napari-reflao dataset store (never deleted).
    """
    path = Path(path)
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return False
    if not overwrite:
        raise StoreExistsError(
            f"{path} already exists; pass overwrite=True (reflao simulate --overwrite) "
            "to replace it, or resume=True (--resume) to continue it"
        )
    if not _looks_like_our_store(path):
        raise StoreExistsError(
            f"{path} exists and is not a napari-reflao dataset store; refusing to "
            "delete it even with overwrite=True"
        )
    return True


def create_store(
    path: str | Path,
    *,
    kind: str,
    n_samples: int,
    n_modes: int,
    image_shape: Sequence[int],
    seed: int,
    scale: float,
    coupling: float = 0.3,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    draw: Any = None,
) -> DatasetStore:
    """Create an empty dataset store, allocated for ``n_samples`` samples.

    Parameters
    ----------
    path
        Directory of the new store (a zarr v3 group).
    kind
        Dataset kind (one of :data:`napari_reflao.datasets.DATASET_KINDS`).
    n_samples
        Samples to allocate (``n_target``), ``>= 1``.
    n_modes
        Zernike modes per path ``J``.
    image_shape
        ``(P, M, M)``: camera planes and pixels of one focus stack.
    seed, scale, coupling
        The modulation recipe's seed, scale factor (dimensionless) and excitation/detection
        coupling (relative, for ``"coupled"``), as given to
        :func:`napari_reflao.datasets.draw_modulations`.
    chunk_size
        Samples per chunk (one atomic append); 64-256 suits 3 x 192 x 192 stacks.
    metadata
        Further plain-data attributes (optics, camera, sample, backend, config and its hash...);
        dataclasses and numpy values are converted to JSON (see :func:`to_plain`).
    overwrite
        Replace an existing store at ``path``. Only a napari-reflao dataset store (or an empty
        directory) is ever deleted.
    draw
        How strength and spectrum were drawn (:class:`~napari_reflao.datasets.Draw`); a range
        draw is recorded as the attribute ``draw`` (its plain form), the recipe (``None``, the
        default) records nothing, as stores always did.

    Returns
    -------
    DatasetStore
        Opened writable, ``len(store) == 0``.

    Raises
    ------
    StoreExistsError
        ``path`` exists and ``overwrite`` is false, or it exists and is not our store.
    """
    from napari_reflao.datasets._recipes import DATASET_KINDS

    zarr = _zarr()
    path = Path(path)
    if kind not in DATASET_KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; allowed kinds are {DATASET_KINDS}")
    sizes = (("n_samples", n_samples, 1), ("n_modes", n_modes, 2), ("chunk_size", chunk_size, 1))
    for name, v, low in sizes:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    shape = tuple(int(s) for s in image_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"image_shape must be (P, M, M) with positive sizes, got {image_shape!r}")
    if check_target(path, overwrite=overwrite):
        shutil.rmtree(path)
    n, c = int(n_samples), int(chunk_size)
    attrs: dict[str, Any] = {
        "format": STORE_FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "recipe": RECIPE,
        "scale": float(scale),
        "coupling": float(coupling),
        "seed": int(seed),
        "n_modes": int(n_modes),
        "image_shape": list(shape),
        "chunk_size": c,
        "n_target": n,
        "n_completed": 0,
        "software_version": __version__,
        "created": _now(),
    }
    extra = to_plain(dict(metadata or {}))
    clash = set(extra) & set(attrs)
    if clash:
        raise ValueError(f"metadata may not set the store's own attributes {sorted(clash)}")
    attrs.update(extra)
    if draw is not None and not draw.is_recipe:
        attrs["draw"] = draw.to_plain()
    attrs["history"] = [{"event": "created", "time": attrs["created"], "version": __version__}]
    group = zarr.open_group(path, mode="w", zarr_format=3)
    _create_arrays(group, n, shape, c, int(n_modes))
    group.attrs.update(attrs)  # last: a store without its attributes is not yet "ours"
    return DatasetStore(group, path, writable=True)


def open_store(path: str | Path, *, writable: bool = False) -> DatasetStore:
    """Open an existing dataset store, checking that nothing it counts is lost.

    Parameters
    ----------
    path
        Directory of the store.
    writable
        Open for :meth:`DatasetStore.append` (generation and resume); default read-only.

    Returns
    -------
    DatasetStore
        ``len(store)`` is the number of completed samples.

    Raises
    ------
    NotADatasetStoreError
        ``path`` does not exist, or is not a napari-reflao dataset store.
    CorruptStoreError
        The store is damaged: an attribute of the wrong type or range, an array ``zarr.json``
        that is missing, unreadable or contradicts the attributes (shape, data type, chunks),
        or a counted chunk whose file is missing or truncated. One line naming the file, the
        samples and the repair.

    Notes
    -----
    Cost: reading three small JSON files and one ``stat`` per counted chunk and array (no
    chunk is read). :func:`~napari_reflao.datasets.verify_store` decodes everything.
    """
    store = _open(Path(path), writable=writable)
    store._require_chunks(range(store.n_counted_chunks))
    return store


def _open(path: Path, *, writable: bool) -> DatasetStore:
    """Open with the metadata validated, without checking chunk files (verify, repair)."""
    zarr = _zarr()
    attrs = _root_attrs(path)
    group = zarr.open_group(path, mode="r+" if writable else "r", zarr_format=3)
    arrays = []
    for name in ARRAYS:
        array, problem = _open_array(path, group, name, attrs)
        if problem is not None:
            raise _array_meta_error(path, name, problem)
        arrays.append(array)
    return DatasetStore(group, path, writable, arrays)
