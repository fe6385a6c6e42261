"""Reading a store for training: a reproducible train/validation split and shuffled batches.

Batches are read a whole chunk (one shard file) at a time and shuffled within a buffer of
chunks: random enough for SGD, and each file is read in one go.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.datasets._store import DatasetStore, open_store

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence
    from pathlib import Path

__all__ = ["iter_batches", "split_indices"]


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

    Raises
    ------
    CorruptStoreError
        A chunk it reads is missing or does not decode (checked as each chunk is read; a path
        is opened with :func:`open_store`, which checks every chunk file first).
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
