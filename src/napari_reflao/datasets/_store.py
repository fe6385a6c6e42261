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
"""

from __future__ import annotations

import json
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao import __version__
from napari_reflao._util import to_plain

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping, Sequence

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "STORE_FORMAT",
    "DatasetStore",
    "NotADatasetStoreError",
    "StoreExistsError",
    "check_target",
    "create_store",
    "iter_batches",
    "open_store",
    "split_indices",
]

STORE_FORMAT = "napari-reflao/focus-stack-dataset"
"""Value of the ``format`` attribute that marks a store as ours."""

FORMAT_VERSION = 1
"""Layout version written into ``format_version``; readers refuse newer versions."""

DEFAULT_CHUNK_SIZE = 128
"""Samples per chunk (one atomic append; 14 MB of 3 x 192 x 192 images before compression)."""

RECIPE = "harmonic 1.5*pi/n over Z2..ZJ, shuffled, random signs (napari_reflao.datasets)"
"""Description of the modulation recipe written into the ``recipe`` attribute."""


class StoreExistsError(FileExistsError, ValueError):
    """A dataset store (or other data) already exists where a new one was asked for."""


class NotADatasetStoreError(FileNotFoundError, ValueError):
    """The path does not exist or does not hold a napari-reflao dataset store."""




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
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- the store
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


def _looks_like_our_store(path: Path) -> bool:
    meta = path / "zarr.json"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("attributes", {}).get("format") == STORE_FORMAT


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

    def __init__(self, group: Any, path: Path, writable: bool) -> None:
        self._group = group
        self.path = path
        self.writable = writable
        self._images = group["images"]
        self._coefficients = group["coefficients"]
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
    def is_complete(self) -> bool:
        """True when every allocated sample has been written."""
        return len(self) >= self.n_target

    def __repr__(self) -> str:
        return (
            f"DatasetStore({str(self.path)!r}, kind={self.kind!r}, "
            f"n_completed={len(self)}, n_target={self.n_target})"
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
        """
        lo, hi = self._range(start, stop)
        return np.asarray(self._images[lo:hi]), np.asarray(self._coefficients[lo:hi])

    def read_coefficients(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Coefficients ``(n, 2, J)`` float32 (radians) of samples ``start .. stop - 1``."""
        lo, hi = self._range(start, stop)
        return np.asarray(self._coefficients[lo:hi])

    def read_image(self, index: int) -> np.ndarray:
        """Focus stack ``(P, M, M)`` uint8 of one sample (reads only that sample's bytes)."""
        i = int(index)
        if not 0 <= i < len(self):
            raise IndexError(f"sample {index} is outside the {len(self)} completed samples")
        return np.asarray(self._images[i])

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
        import zarr

        # encode a shard's per-sample inner chunks in one batch, not one task each: a third
        # less CPU per append (docs/datasets.md)
        with zarr.config.set({"codec_pipeline.batch_size": max(self.chunk_size, 1)}):
            self._images[start:stop] = images
            self._coefficients[start:stop] = coefficients.astype(np.float32)
        self._set_attrs(n_completed=stop)
        return stop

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
    attrs["history"] = [{"event": "created", "time": attrs["created"], "version": __version__}]
    group = zarr.open_group(path, mode="w", zarr_format=3)
    group.create_array(
        "images",
        shape=(n, *shape),
        chunks=(1, *shape),
        shards=(c, *shape),
        dtype="uint8",
        fill_value=0,
        compressors=_image_codecs(),
        dimension_names=("sample", "plane", "y", "x"),
    )
    group.create_array(
        "coefficients",
        shape=(n, 2, int(n_modes)),
        chunks=(c, 2, int(n_modes)),
        dtype="float32",
        fill_value=0.0,
        compressors=_coefficient_codecs(),
        dimension_names=("sample", "path", "mode"),
    )
    group.attrs.update(attrs)  # last: a store without its attributes is not yet "ours"
    return DatasetStore(group, path, writable=True)


def open_store(path: str | Path, *, writable: bool = False) -> DatasetStore:
    """Open an existing dataset store.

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
    """
    zarr = _zarr()
    path = Path(path)
    if not path.exists():
        raise NotADatasetStoreError(f"dataset store {path} does not exist")
    if not _looks_like_our_store(path):
        raise NotADatasetStoreError(
            f"{path} is not a napari-reflao dataset store (no zarr v3 group with "
            f"format={STORE_FORMAT!r})"
        )
    group = zarr.open_group(path, mode="r+" if writable else "r", zarr_format=3)
    attrs = dict(group.attrs)
    version = attrs.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise NotADatasetStoreError(
            f"{path} has store format version {version!r}; this napari-reflao "
            f"({__version__}) reads versions up to {FORMAT_VERSION}"
        )
    for name in ("images", "coefficients"):
        if name not in group:
            raise NotADatasetStoreError(f"{path} is missing its {name!r} array")
    return DatasetStore(group, path, writable)


# ----------------------------------------------------------------------------- reading for training
def split_indices(n: int, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic random train/validation split of samples ``0 .. n - 1``.

    Parameters
    ----------
    n
        Number of samples (``len(store)``).
    val_fraction
        Fraction of samples for validation, in ``[0, 1)``; ``round(n * val_fraction)`` samples.
    seed
        Seed of the split (integer >= 0): the same ``(n, val_fraction, seed)`` always gives the
        same split.

    Returns
    -------
    train, val : ndarray of int64
        Disjoint, sorted sample indices covering ``0 .. n - 1``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    f = float(val_fraction)
    if not 0.0 <= f < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    n_val = round(int(n) * f)
    perm = np.random.default_rng(np.random.SeedSequence(int(seed))).permutation(int(n))
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def _as_store(store: DatasetStore | str | Path) -> DatasetStore:
    return store if isinstance(store, DatasetStore) else open_store(store)


def _check_indices(indices: Any, n: int) -> np.ndarray:
    idx = np.arange(n, dtype=np.int64) if indices is None else np.asarray(indices)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise ValueError("indices must be a 1-D sequence of integer sample indices")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"indices must lie in [0, {n}) (the completed samples)")
    return idx


def iter_batches(
    store: DatasetStore | str | Path,
    batch_size: int,
    *,
    indices: Sequence[int] | np.ndarray | None = None,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = False,
    buffer_chunks: int = 4,
    return_indices: bool = False,
) -> Iterator[tuple[np.ndarray, ...]]:
    """Batches of samples for training, read a whole chunk at a time.

    Parameters
    ----------
    store
        An open store or its path.
    batch_size
        Samples per batch, ``>= 1``.
    indices
        Samples to draw from (e.g. one side of :func:`split_indices`); default all completed.
    shuffle
        Shuffle the order of chunks, then samples within a buffer of ``buffer_chunks`` chunks
        (a shuffle buffer: random enough for SGD, and each chunk is read in one go; a chunk of
        which ``indices`` selects at most a quarter is read sample by sample instead). Without
        shuffling, samples come in increasing index order.
    seed
        Seed of the shuffle; pass e.g. ``seed + epoch`` for a new order every epoch.
    drop_last
        Drop a final batch smaller than ``batch_size``.
    buffer_chunks
        Chunks held in memory at once (about 14 MB each at 3 x 192 x 192).
    return_indices
        Also yield the sample indices of each batch.

    Yields
    ------
    images : ndarray, (B, P, M, M) uint8
        Camera counts (not normalised).
    coefficients : ndarray, (B, 2, J) float32
        Excitation and detection coefficients, radians.
    indices : ndarray, (B,) int64
        Only with ``return_indices``.
    """
    st = _as_store(store)
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)):
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if buffer_chunks < 1:
        raise ValueError(f"buffer_chunks must be >= 1, got {buffer_chunks!r}")
    idx = np.sort(_check_indices(indices, len(st)))
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    c = st.chunk_size
    chunk_of = idx // c
    chunks, first = np.unique(chunk_of, return_index=True)
    bounds = [*first.tolist(), idx.size]
    members = {int(k): idx[bounds[i] : bounds[i + 1]] for i, k in enumerate(chunks)}
    order = rng.permutation(chunks) if shuffle else chunks
    empty_i = np.empty((0, *st.image_shape), dtype=np.uint8)
    empty_c = np.empty((0, 2, st.n_modes), dtype=np.float32)
    left: tuple[np.ndarray, ...] = (empty_i, empty_c, np.empty(0, dtype=np.int64))
    for g in range(0, len(order), buffer_chunks):
        parts_i, parts_c, parts_x = [left[0]], [left[1]], [left[2]]
        for k in order[g : g + buffer_chunks]:
            rows = members[int(k)]
            lo = int(k) * c
            hi = min(lo + c, len(st))
            if 4 * len(rows) <= hi - lo:  # a sparse subset: read just its samples
                parts_i.append(np.stack([st.read_image(int(r)) for r in rows]))
                parts_c.append(st.read_coefficients(lo, hi)[rows - lo])
            else:  # one read of the whole shard beats many small ones
                images, coefficients = st.read(lo, hi)
                parts_i.append(images[rows - lo])
                parts_c.append(coefficients[rows - lo])
            parts_x.append(rows)
        pool_i, pool_c, pool_x = (np.concatenate(p) for p in (parts_i, parts_c, parts_x))
        if shuffle:
            perm = rng.permutation(len(pool_x))
            pool_i, pool_c, pool_x = pool_i[perm], pool_c[perm], pool_x[perm]
        n_full = len(pool_x) // batch_size
        for b in range(n_full):
            s = slice(b * batch_size, (b + 1) * batch_size)
            out = (pool_i[s], pool_c[s], pool_x[s])
            yield out if return_indices else out[:2]
        r = slice(n_full * batch_size, None)
        left = (pool_i[r], pool_c[r], pool_x[r])
    if len(left[2]) and not drop_last:
        yield left if return_indices else left[:2]
