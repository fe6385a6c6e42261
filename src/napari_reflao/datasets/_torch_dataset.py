"""A dataset store as a ``torch.utils.data.Dataset``.

Kept apart from ``_store`` so that importing :mod:`napari_reflao.datasets` does not import torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Dataset

from napari_reflao.datasets._batches import _check_indices
from napari_reflao.datasets._store import DatasetStore, open_store

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["FocusStackDataset"]


class FocusStackDataset(Dataset):  # type: ignore[type-arg]
    """Samples of a dataset store as torch tensors, for a ``DataLoader``.

    Parameters
    ----------
    path
        Directory of the store.
    indices
        Sample indices this dataset exposes (e.g. one side of
        :func:`~napari_reflao.datasets.split_indices`); default all samples completed when it is
        opened.

    Notes
    -----
    ``dataset[i]`` returns ``(images, coefficients)``: the focus stack of sample ``indices[i]``
    as a uint8 tensor ``(P, M, M)`` (camera counts, *not* normalised) and its coefficients as a
    float32 tensor ``(2, J)`` (row 0 excitation, row 1 detection, radians). Each item reads only
    its own sample from disk (one inner chunk of the sharded images array); the coefficients are
    held in memory (8 J bytes per sample). For the throughput of training on whole chunks use
    :func:`~napari_reflao.datasets.iter_batches`.

    Safe with ``DataLoader(num_workers > 0)``: the store is reopened in each worker.

    A damaged store raises :class:`~napari_reflao.datasets.CorruptStoreError` (from opening,
    reading the coefficients, or the item whose chunk is lost), never a stack of zeros.
    """

    def __init__(self, path: str | Path, indices: Sequence[int] | np.ndarray | None = None) -> None:
        self.path = Path(path)
        store = open_store(self.path)
        self.indices = _check_indices(indices, len(store))
        self._coefficients = store.read_coefficients()
        self.attrs: dict[str, Any] = store.attrs
        self._store: DatasetStore | None = store

    def __len__(self) -> int:
        return int(self.indices.size)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(self)
        k = int(i)
        if not -n <= k < n:
            raise IndexError(f"index {i} out of range for a dataset of {n} samples")
        j = int(self.indices[k])
        if self._store is None:
            self._store = open_store(self.path)
        image = torch.from_numpy(np.ascontiguousarray(self._store.read_image(j)))
        coefficients = torch.from_numpy(self._coefficients[j].copy())
        return image, coefficients

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_store"] = None  # reopened lazily in the worker process
        return state

    def __repr__(self) -> str:
        return f"FocusStackDataset({str(self.path)!r}, n={len(self)})"
