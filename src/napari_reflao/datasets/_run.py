"""One generation run: open or create the store, then render and write it chunk by chunk.

Chunks are rendered in order and handed to :class:`_ChunkWriter`, which compresses and writes
the previous one while the next renders; a chunk is counted only once written, so whatever
stops the run (an exception, a consumer that closes the generator) keeps every chunk yielded.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from napari_reflao._util import to_plain
from napari_reflao.datasets._format import DEFAULT_CHUNK_SIZE
from napari_reflao.datasets._lock import store_lock
from napari_reflao.datasets._render import _Source
from napari_reflao.datasets._resume import (
    _beside,
    _is_empty_dir,
    _remove_stale_beside,
    _swap,
    open_to_resume,
    repair_chunks,
)
from napari_reflao.datasets._store import _open, check_target, create_store

if TYPE_CHECKING:
    from collections.abc import Generator, Iterator

    import numpy as np

    from napari_reflao.datasets._dask import DaskRenderer
    from napari_reflao.datasets._request import _Request
    from napari_reflao.datasets._store import DatasetStore

__all__ = ["GenerationReport"]


@dataclass
class GenerationReport:
    """What one generation run did.

    Attributes
    ----------
    path
        The store.
    kind, backend
        Dataset kind and backend.
    n_samples
        Samples the store is allocated for (``n_target``).
    n_completed
        Completed samples after this run.
    start
        First sample written by this run (``> 0`` when resuming).
    n_generated
        Samples rendered / acquired and written by this run.
    elapsed_s, render_s, write_s
        Wall time of the run, of rendering (or acquiring) and of writing to the store
        (compression and file writes, on the writer thread), seconds.
    write_wait_s
        Seconds generation was blocked waiting for writes (the part of ``write_s`` that
        rendering did not hide).
    resumed
        Whether an existing store was continued.
    repaired_chunks
        Chunks a repair (``repair=True``) rewrote, in order.
    relabelled_chunks
        Those of them of which only the labels were rewritten (drawn again from
        ``(seed, index)``; their images were sound and are not re-rendered).
    n_repaired
        Counted samples in those chunks.
    repaired_metadata
        Arrays whose damaged ``zarr.json`` a repair rebuilt from the attributes.
    """

    path: Path
    kind: str
    backend: str
    n_samples: int
    n_completed: int
    start: int
    n_generated: int = 0
    elapsed_s: float = 0.0
    render_s: float = 0.0
    write_s: float = 0.0
    write_wait_s: float = 0.0
    resumed: bool = False
    repaired_chunks: list[int] = field(default_factory=list)
    relabelled_chunks: list[int] = field(default_factory=list)
    n_repaired: int = 0
    repaired_metadata: list[str] = field(default_factory=list)

    @property
    def samples_per_s(self) -> float:
        """Samples written per second of wall time (0 when nothing was generated)."""
        return self.n_generated / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON summary (adds ``samples_per_s``)."""
        d = asdict(self)
        d["path"] = str(self.path)
        d["samples_per_s"] = self.samples_per_s
        plain: dict[str, Any] = to_plain(d)
        return plain


class _ChunkWriter:
    """Appends chunks to a store in order, one at a time, on a background thread or inline."""

    def __init__(self, store: DatasetStore, background: bool) -> None:
        self._store = store
        self._pool = ThreadPoolExecutor(1, "reflao-dataset-writer") if background else None
        self._future: Future[None] | None = None
        self._written_inline = False
        self.samples = 0  # samples written
        self.busy_s = 0.0  # seconds spent writing
        self.wait_s = 0.0  # seconds the producer was blocked by writes

    def retarget(self, store: DatasetStore) -> None:
        """Append to ``store`` from now on (the store moved: an overwrite's swap). Idle only."""
        assert self._future is None
        self._store = store

    def _write(self, images: np.ndarray, coeffs: np.ndarray) -> None:
        t = time.perf_counter()
        self._store.append(images, coeffs)
        self.samples += len(images)
        self.busy_s += time.perf_counter() - t

    def submit(self, images: np.ndarray, coeffs: np.ndarray) -> None:
        """Write a chunk, in the background (returning at once) or inline; then :meth:`wait`."""
        self.wait()
        if self._pool is not None:
            self._future = self._pool.submit(self._write, images, coeffs)
            return
        t = time.perf_counter()
        self._write(images, coeffs)
        self.wait_s += time.perf_counter() - t
        self._written_inline = True

    def wait(self) -> bool:
        """Block until the last submitted chunk is counted; True if one was waiting."""
        future, self._future = self._future, None
        if future is None:
            inline, self._written_inline = self._written_inline, False
            return inline
        t = time.perf_counter()
        try:
            future.result()
        finally:
            self.wait_s += time.perf_counter() - t
        return True

    def close(self, raise_errors: bool = True) -> None:
        """Wait for the chunk in flight, then stop the thread."""
        try:
            self.wait()
        except Exception:
            if raise_errors:
                raise
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)


def run(
    path: str | Path, request: _Request, *, repair_only: bool = False
) -> Generator[tuple[int, int], None, GenerationReport]:
    """Generate what ``request`` asks at ``path``, yielding ``(n_done, n_total)`` per chunk.

    :func:`~napari_reflao.datasets.iter_generate`; ``repair_only`` stops after the repair
    (:func:`~napari_reflao.datasets.repair_store`).
    """
    req = request.checked()
    path = Path(path)
    with contextlib.ExitStack() as hold:
        # one writer at a time, whatever the interleaving: held from before the store is
        # looked at until the last chunk is counted (or the run stops)
        hold.enter_context(store_lock(path))
        source = _Source(req)
        renderer = None
        if req.scheduler is not None:  # workers render, this process writes (docs/datasets.md)
            from napari_reflao.datasets._dask import DaskRenderer, dask_client

            renderer = DaskRenderer(hold.enter_context(dask_client(req.scheduler)), req)
        report = yield from _locked_run(path, req, source, renderer, repair_only)
    return report


def _locked_run(
    path: Path, req: _Request, source: _Source, renderer: DaskRenderer | None,
    repair_only: bool,
) -> Generator[tuple[int, int], None, GenerationReport]:
    """:func:`run` once the store's lock is held (and the Dask client, if any, connected)."""
    t_start = time.perf_counter()
    resumed = req.resume and path.exists() and not _is_empty_dir(path)
    replacing = False  # an existing store is being replaced: the new one grows beside it
    target = path
    repaired_metadata: list[str] = []
    if resumed:
        store, repaired_metadata = open_to_resume(path, req, source, repair_only=repair_only)
        created_here = False
    else:
        replacing = check_target(path, overwrite=req.overwrite)  # before the devices move
        if replacing:
            # nothing of the old store is removed until the new one has its first chunk
            target = _beside(path, "new")
            _remove_stale_beside(path)
        image_shape = source.learn_shape()  # a microscope may have to snap sample 0 first
        try:
            store = create_store(
                target,
                kind=req.kind,
                n_samples=req.n_samples,
                n_modes=req.n_modes,
                image_shape=image_shape,
                seed=req.seed,
                scale=req.scale,
                coupling=req.coupling,
                draw=req.draw,
                chunk_size=req.chunk_size if req.chunk_size is not None else DEFAULT_CHUNK_SIZE,
                metadata=source.metadata,
                overwrite=False,
            )
        except BaseException:
            if replacing:  # e.g. a full disk: the half-made sibling goes, the old store stays
                shutil.rmtree(target, ignore_errors=True)
            raise
        created_here = True

    start = len(store) if store.is_complete else store.next_chunk_start
    assert req.backend is not None
    report = GenerationReport(
        path=path, kind=req.kind, backend=req.backend, n_samples=store.n_target,
        n_completed=len(store), start=start, resumed=resumed,
        repaired_metadata=repaired_metadata,
    )
    total = store.n_target
    writer = _ChunkWriter(store, background=req.background_writes)

    def counted() -> tuple[int, int]:
        report.n_completed = len(store)
        report.n_generated = writer.samples
        report.write_s = writer.busy_s
        report.write_wait_s = writer.wait_s
        report.elapsed_s = time.perf_counter() - t_start
        return len(store), total

    def swap_in() -> None:
        """Put the new store (its first chunk counted) where the old one was."""
        nonlocal store, replacing
        _swap(target, path)
        replacing = False
        store = _open(path, writable=True)
        writer.retarget(store)

    try:
        if req.repair:
            t0 = time.perf_counter()
            render = source.render if renderer is None else renderer.render
            repair_chunks(store, render, req, report)
            report.render_s += time.perf_counter() - t0
        yield len(store), total
        stop = start if repair_only else total
        starts = range(start, stop, store.chunk_size)
        for _lo, coeffs, images, render_s in _chunks(starts, req, source, renderer, total,
                                                      store.image_shape):
            report.render_s += render_s
            # the previous chunk was written while this one rendered; report it, then hand
            # this one over (a consumer that stops us at the yield keeps exactly what it saw)
            if writer.wait():
                if replacing:
                    swap_in()
                yield counted()
            writer.submit(images, coeffs)
        if writer.wait():
            if replacing:
                swap_in()
            yield counted()
    except BaseException:
        writer.close(raise_errors=False)  # the chunk in flight is now complete or uncounted
        if created_here and len(store) == 0:  # nothing kept: leave no empty store behind
            shutil.rmtree(target, ignore_errors=True)  # (an old store being replaced stays)
        elif replacing:  # the first chunk made it: the new store replaces the old, resumable
            try:
                swap_in()
            except OSError:  # leave both where they are; open_store's error points at them
                pass
        raise
    writer.close()
    counted()
    return report


def _chunks(
    starts: range, req: _Request, source: _Source, renderer: DaskRenderer | None, total: int,
    shape: tuple[int, ...],
) -> Iterator[tuple[int, np.ndarray, np.ndarray, float]]:
    """``(lo, coefficients, images, render seconds)`` of each chunk, in order.

    Rendered here, or on Dask workers (seconds then are those spent waiting for them). The
    coefficients are drawn here either way: what is stored is exactly what was shown.
    """
    if renderer is not None:
        yield from renderer.chunks(starts, req.coefficients, total, shape)
        return
    for lo in starts:
        coeffs = req.coefficients(lo, min(lo + starts.step, total) - lo)
        t0 = time.perf_counter()
        images = source.render(lo, coeffs, shape)
        yield lo, coeffs, images, time.perf_counter() - t0
