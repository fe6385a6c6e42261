"""Training data: random modulation recipes, dataset generation and storage.

Import from here, not from the underscore modules. :class:`FocusStackDataset` (a torch
``Dataset``) is imported on first use, so that importing this package does not import torch.
"""

from __future__ import annotations

from typing import Any

from napari_reflao.datasets._batches import iter_batches, split_indices
from napari_reflao.datasets._errors import (
    CorruptStoreError,
    NotADatasetStoreError,
    StoreExistsError,
)
from napari_reflao.datasets._format import DEFAULT_CHUNK_SIZE
from napari_reflao.datasets._generate import (
    BACKENDS,
    Acquisition,
    GenerationReport,
    generate_dataset,
    iter_generate,
    noise_rng,
    repair_store,
)
from napari_reflao.datasets._lock import StoreLockedError
from napari_reflao.datasets._recipes import (
    DATASET_KINDS,
    STRENGTHS,
    Draw,
    draw_modulation,
    draw_modulations,
    draw_spectra,
    recipe_coefficients,
    recipe_rms,
)
from napari_reflao.datasets._store import DatasetStore, create_store, open_store
from napari_reflao.datasets._verify import StoreProblem, StoreReport, verify_store

__all__ = [
    "BACKENDS",
    "DATASET_KINDS",
    "DEFAULT_CHUNK_SIZE",
    "STRENGTHS",
    "Acquisition",
    "CorruptStoreError",
    "DatasetStore",
    "Draw",
    "FocusStackDataset",
    "GenerationReport",
    "NotADatasetStoreError",
    "StoreExistsError",
    "StoreLockedError",
    "StoreProblem",
    "StoreReport",
    "create_store",
    "draw_modulation",
    "draw_modulations",
    "draw_spectra",
    "generate_dataset",
    "iter_batches",
    "iter_generate",
    "noise_rng",
    "open_store",
    "recipe_coefficients",
    "recipe_rms",
    "repair_store",
    "split_indices",
    "verify_store",
]


def __getattr__(name: str) -> Any:
    if name == "FocusStackDataset":
        from napari_reflao.datasets._torch_dataset import FocusStackDataset

        return FocusStackDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
