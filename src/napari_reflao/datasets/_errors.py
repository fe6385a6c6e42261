"""The errors a dataset store raises, and the one-line messages that name the damage.

Every message names the store, the damaged file (a chunk with the samples it holds, or a
metadata file) and what to do: :func:`repair_command` for what can be re-rendered, a backup for
the root attributes, which nothing rebuilds.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = [
    "CorruptStoreError",
    "NotADatasetStoreError",
    "StoreExistsError",
    "repair_command",
]


class StoreExistsError(FileExistsError, ValueError):
    """A dataset store (or other data) already exists where a new one was asked for."""


class NotADatasetStoreError(FileNotFoundError, ValueError):
    """The path does not exist or does not hold a napari-reflao dataset store."""


class CorruptStoreError(ValueError):
    """A dataset store is damaged: data it counts is lost, or its metadata was edited.

    Raised by every read path (:func:`open_store`, :meth:`DatasetStore.read`,
    :func:`iter_batches`, ``FocusStackDataset``, resuming) instead of reading fill values or
    failing deep inside zarr. The message is one line: the store, the damaged file (a chunk such
    as ``images/c/1/0/0/0`` with the samples it holds, or a metadata file) and what to do.

    Attributes
    ----------
    path
        The store.
    key
        The damaged file, relative to the store (``"images/c/1/0/0/0"``,
        ``"coefficients/zarr.json"``, ``"zarr.json"``), or ``None``.
    samples
        Half-open range ``(start, stop)`` of the samples the damaged chunk holds, or ``None``
        for metadata.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | Path,
        key: str | None = None,
        samples: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(message)
        self.path = Path(path)
        self.key = key
        self.samples = samples


def repair_command(path: str | Path) -> str:
    """The command that repairs a damaged store (re-renders lost chunks, rewrites metadata)."""
    return f"reflao simulate --resume --repair --out {path}"


def _samples_text(samples: tuple[int, int]) -> str:
    lo, hi = samples
    return f"sample {lo}" if hi - lo == 1 else f"samples {lo}-{hi - 1}"


def _chunk_error(
    path: Path, key: str, samples: tuple[int, int], problem: str, more: Sequence[str] = ()
) -> CorruptStoreError:
    """The error for a counted chunk that is lost (``more``: further damaged chunks' keys)."""
    also = ""
    if more:
        shown = ", ".join(more[:3]) + (f" and {len(more) - 3} more" if len(more) > 3 else "")
        also = f" (also damaged: {shown})"
    return CorruptStoreError(
        f"dataset store {path} is damaged: chunk {key} ({_samples_text(samples)}) {problem}"
        f"{also}; run `{repair_command(path)}` to re-render the lost samples from (seed, index)",
        path=path, key=key, samples=samples,
    )


def _array_meta_error(path: Path, name: str, problem: str) -> CorruptStoreError:
    """The error for an array's ``zarr.json`` that contradicts the store's attributes."""
    key = f"{name}/zarr.json"
    return CorruptStoreError(
        f"dataset store {path} is damaged: {key} {problem}; run `{repair_command(path)}` to "
        "rewrite it from the store's attributes",
        path=path, key=key,
    )


def _root_error(path: Path, problem: str) -> CorruptStoreError:
    """The error for damaged root attributes (the dataset's description: nothing rebuilds it)."""
    return CorruptStoreError(
        f"dataset store {path} is damaged: {problem}; restore {path / 'zarr.json'} from a "
        "backup, or delete the store and generate it again",
        path=path, key="zarr.json",
    )


def _one_line(exc: BaseException, limit: int = 120) -> str:
    """``Type: message`` of an exception on one line, at most ``limit`` characters."""
    # the first sentence only: zarr's checksum error goes on with raw bytes reprs
    text = " ".join(f"{type(exc).__name__}: {str(exc).split('. ')[0]}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
