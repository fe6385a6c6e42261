"""Where samples come from (:class:`DataSource`), and the finite sources: arrays and stores.

A finite source splits its samples into training and validation once, by a seeded
permutation, and cuts each epoch's seeded order of the training samples into one equal
contiguous block per process.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np

from napari_reflao._util import check_int, to_plain
from napari_reflao.datasets import DATASET_KINDS, iter_batches, open_store, split_indices

if TYPE_CHECKING:
    import os
    from collections.abc import Iterator

    import torch

Batch = tuple[Any, Any]  # (uint8 (B, P, M, M), float32 (B, 2, J)); numpy or torch


class DataSource(Protocol):
    """Where training and validation samples come from.

    Batches are ``(images, coefficients)``: uint8 ``(B, P, M, M)`` and float32 ``(B, 2, J)``
    (rows exc, det; radians), as numpy arrays or torch tensors.
    """

    kind: str
    n_modes: int
    input_shape: tuple[int, int, int]

    def describe(self) -> dict[str, Any]:
        """Plain JSON provenance; a resumed run must describe its data identically."""
        ...

    def optical_params(self) -> dict[str, Any]:
        """Optics of the data (plain dict), stored in the model metadata."""
        ...

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Prepare for training on ``device`` as process ``rank`` of ``world_size``."""
        ...

    def train_steps(self, batch_size: int) -> int | None:
        """Steps in one pass over the training samples per process; ``None``: endless."""
        ...

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """``n_steps`` batches of this process, from step ``first_step`` of ``epoch``.

        ``global_step`` is the run's step count at ``first_step`` (endless sources index their
        stream by it).
        """
        ...

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The share of the fixed validation set of this process."""
        ...


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation indices (the store API's :func:`split_indices`), both non-empty."""
    if not (0.0 < float(val_fraction) < 1.0):
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    train_idx, val_idx = split_indices(int(n), float(val_fraction), int(seed))
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError(
            f"{n} samples with val_fraction={val_fraction} leave an empty training or "
            "validation set; use more samples or another val_fraction"
        )
    return train_idx, val_idx


def _sub_seed(*words: int) -> int:
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


class _IndexedSource:
    """Shared logic of finite sources.

    A seeded training/validation split, and per epoch an order of the training samples cut
    into one equal contiguous block per process.
    """

    kind: str
    n_modes: int
    input_shape: tuple[int, int, int]

    def __init__(self, n: int, val_fraction: float, seed: int) -> None:
        self.val_fraction = float(val_fraction)
        self.seed = check_int(seed, "seed", 0)
        self.train_idx, self.val_idx = _split(n, self.val_fraction, self.seed)
        self.rank, self.world_size = 0, 1

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        raise NotImplementedError

    def _epoch_order(self, epoch: int) -> np.ndarray:
        """All training indices in the order of ``epoch`` (a seeded permutation)."""
        return np.random.default_rng([self.seed, 0xE90C, epoch]).permutation(self.train_idx)

    def setup(self, device: torch.device, rank: int, world_size: int) -> None:
        """Remember this process's rank (finite sources read on the CPU)."""
        self.rank, self.world_size = rank, world_size

    def _per_rank(self) -> int:
        return len(self.train_idx) // self.world_size

    def train_steps(self, batch_size: int) -> int | None:
        """Full batches in one pass per process (the last partial batch is dropped)."""
        return self._per_rank() // batch_size

    def _epoch_block(self, epoch: int) -> np.ndarray:
        per = self._per_rank()
        return self._epoch_order(epoch)[self.rank * per : (self.rank + 1) * per]

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches ``first_step .. first_step + n_steps - 1`` of this rank's block of ``epoch``."""
        block = self._epoch_block(epoch)
        idx = block[first_step * batch_size : (first_step + n_steps) * batch_size]
        return self._read(idx, batch_size)

    def val_batches(self, batch_size: int) -> Iterator[Batch]:
        """The validation samples of this rank, in order."""
        per = math.ceil(len(self.val_idx) / self.world_size)
        return self._read(self.val_idx[self.rank * per : (self.rank + 1) * per], batch_size)


class ArraySource(_IndexedSource):
    """In-memory samples.

    Parameters
    ----------
    images
        uint8 ``(N, P, M, M)`` focus stacks.
    coefficients
        ``(N, 2, J)`` excitation/detection coefficients (radians).
    kind
        Dataset kind the samples follow.
    val_fraction, seed
        Validation split (``napari_reflao.datasets.split_indices``) and epoch order.
    optical_params
        Optics the images came from (plain dict), for the model metadata.
    name
        A label for provenance.
    """

    def __init__(
        self,
        images: np.ndarray,
        coefficients: np.ndarray,
        kind: str,
        *,
        val_fraction: float = 0.1,
        seed: int = 0,
        optical_params: dict[str, Any] | None = None,
        name: str = "arrays",
    ) -> None:
        images = np.asarray(images)
        coefficients = np.asarray(coefficients, dtype=np.float32)
        if images.dtype != np.uint8 or images.ndim != 4:
            raise ValueError(
                f"images must be uint8 (N, P, M, M), got {images.dtype} {images.shape}"
            )
        if coefficients.ndim != 3 or coefficients.shape[:2] != (images.shape[0], 2):
            raise ValueError(
                f"coefficients must be (N, 2, J) with N = {images.shape[0]}, "
                f"got {coefficients.shape}"
            )
        if kind not in DATASET_KINDS:
            raise ValueError(f"unknown dataset kind {kind!r}")
        self.images, self.coefficients = images, coefficients
        self.kind, self.n_modes = kind, int(coefficients.shape[2])
        self.input_shape = tuple(int(s) for s in images.shape[1:])  # type: ignore[assignment]
        self._optics = to_plain(dict(optical_params or {}))
        self.name = name
        super().__init__(images.shape[0], val_fraction, seed)

    def describe(self) -> dict[str, Any]:
        """Provenance: name, size, shape, kind, split, a digest of the arrays."""
        h = hashlib.sha256(np.ascontiguousarray(self.images).tobytes())
        h.update(np.ascontiguousarray(self.coefficients).tobytes())
        return {
            "source": "arrays", "name": self.name, "n_samples": int(self.images.shape[0]),
            "kind": self.kind, "n_modes": self.n_modes, "input_shape": list(self.input_shape),
            "val_fraction": self.val_fraction, "seed": self.seed, "sha256": h.hexdigest(),
        }

    def optical_params(self) -> dict[str, Any]:
        """The optics passed at construction."""
        return dict(self._optics)

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        for s in range(0, len(indices), batch_size):
            i = indices[s : s + batch_size]
            yield self.images[i], self.coefficients[i]


class StoreSource(_IndexedSource):
    """A zarr dataset store (``napari_reflao.datasets.open_store`` / ``iter_batches``).

    Parameters
    ----------
    path
        The store.
    val_fraction, seed
        Validation split (``napari_reflao.datasets.split_indices``) and epoch order.

    Notes
    -----
    The store is read a whole chunk at a time. Each epoch the chunks are put in a seeded random
    order, the training samples in that order are cut into one contiguous block per process
    (so each process reads about ``1 / world_size`` of the chunks), and each process draws its
    batches from its block with ``iter_batches(..., shuffle=True)`` (a shuffle buffer over a
    few chunks). Resuming in the middle of an epoch reads and skips the batches already done.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, val_fraction: float = 0.1, seed: int = 0
    ) -> None:
        self.path = Path(path)
        self.store = open_store(self.path)
        n = len(self.store)
        if n < 2:
            raise ValueError(f"dataset {self.path} holds {n} samples; training needs at least 2")
        attrs = self.store.attrs
        self.kind = str(attrs.get("kind"))
        if self.kind not in DATASET_KINDS:
            raise ValueError(f"dataset {self.path} has unknown kind {self.kind!r}")
        self.n_modes = int(attrs["n_modes"])
        self.input_shape = tuple(int(s) for s in attrs["image_shape"])  # type: ignore[assignment]
        self.chunk_size = int(attrs.get("chunk_size", 1))
        self._attrs = attrs
        super().__init__(n, val_fraction, seed)

    def describe(self) -> dict[str, Any]:
        """Provenance: path, size, kind, split and the store's identifying attrs."""
        keep = ("kind", "recipe", "scale", "coupling", "seed", "n_modes", "image_shape",
                "backend", "config_sha256", "created", "software_version")
        return {
            "source": "store", "path": str(self.path.resolve()), "n_samples": len(self.store),
            "kind": self.kind, "n_modes": self.n_modes, "input_shape": list(self.input_shape),
            "val_fraction": self.val_fraction, "seed": self.seed,
            "attrs": {k: to_plain(self._attrs[k]) for k in keep if k in self._attrs},
        }

    def optical_params(self) -> dict[str, Any]:
        """The store's optics, camera, sample and recipe (attrs), as plain data."""
        keep = ("optics", "camera", "sample", "scale", "coupling", "backend", "config")
        return {k: to_plain(self._attrs[k]) for k in keep if k in self._attrs}

    def _epoch_order(self, epoch: int) -> np.ndarray:
        chunk_of = self.train_idx // self.chunk_size
        chunks = np.unique(chunk_of)
        order = np.random.default_rng([self.seed, 0xE90C, epoch]).permutation(chunks)
        rank_of_chunk = np.empty(int(chunks.max()) + 1, dtype=np.int64)
        rank_of_chunk[order] = np.arange(order.size)
        return self.train_idx[np.argsort(rank_of_chunk[chunk_of], kind="stable")]

    def train_batches(
        self, epoch: int, first_step: int, n_steps: int, global_step: int, batch_size: int
    ) -> Iterator[Batch]:
        """Batches ``first_step .. first_step + n_steps - 1`` of this rank's block of ``epoch``."""
        block = self._epoch_block(epoch)
        it = self._batches(
            batch_size, indices=block, shuffle=True,
            seed=_sub_seed(self.seed, 0xB10C, epoch, self.rank), drop_last=True,
        )
        return itertools.islice(it, first_step, first_step + n_steps)

    def _read(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        if len(indices) == 0:
            return iter(())
        idx = np.asarray(indices)
        return iter(self._batches(batch_size, indices=idx, shuffle=False))

    def _batches(self, batch_size: int, **options: Any) -> Iterator[Batch]:
        # without return_indices a batch of iter_batches is the pair (images, coefficients)
        return cast("Iterator[Batch]", iter_batches(self.store, batch_size, **options))
