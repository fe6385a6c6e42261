"""Dataset generation: random modulations -> focus stacks -> a resumable dataset store.

Two backends write the same store:

``"direct"``
    Renders with :class:`~napari_reflao.optics.ForwardModel` (numpy, single precision) in
    batches, chunk by chunk.
``"devices"``
    Drives a microscope (simulated or real) through an acquisition object, one sample at a
    time: ``acquisition.display(exc_rad, det_rad)`` then ``acquisition.snap_stack()``, flushing
    to the store once per chunk. :mod:`napari_reflao.acquisition` builds such an object from a
    Micro-Manager config file; anything with these two methods works (see :class:`Acquisition`).

Reproducibility: sample ``i`` depends only on ``(seed, i)``. Its coefficients are
``draw_modulation(kind, seed, i, ...)``; with the direct backend its camera noise is drawn from
its own generator, ``SeedSequence(seed, spawn_key=(i, NOISE_STREAM))``. So neither the chunk
size nor the batch size nor an interruption changes a sample, and a resumed dataset is
byte-identical to one generated in one go.
"""

from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from napari_reflao import __version__
from napari_reflao._blas import one_blas_thread
from napari_reflao._util import check_int, from_plain, sha256_file, to_plain
from napari_reflao.datasets._recipes import draw_modulations
from napari_reflao.datasets._store import (
    ARRAYS,
    DEFAULT_CHUNK_SIZE,
    RECIPE,
    DatasetStore,
    _looks_like_our_store,
    _now,
    _one_line,
    _open,
    _root_attrs,
    check_target,
    create_store,
    first_difference,
    lookup,
    open_store,
)
from napari_reflao.datasets._verify import (
    damaged_array_metadata,
    rewrite_array_metadata,
    verify_store,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Generator

    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample

__all__ = [
    "BACKENDS",
    "NOISE_STREAM",
    "Acquisition",
    "GenerationReport",
    "generate_dataset",
    "iter_generate",
    "noise_rng",
    "repair_store",
]

BACKENDS: tuple[str, ...] = ("direct", "devices")
"""Generation backends: direct simulation, or a microscope through an acquisition object."""

NOISE_STREAM = 0x6E6F6973
"""Second spawn-key word of the camera-noise generators (keeps them apart from the recipe's)."""

DEFAULT_SCALE = 0.25
"""Default recipe scale: the largest round value the default 128-pixel pupil grid samples
(the literal recipe, ``scale = 1``, needs ``pupil_size_px = 256``)."""

# attributes that must agree between a store and a request to resume it
_IDENTITY = (
    "kind",
    "recipe",
    "scale",
    "coupling",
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


@runtime_checkable
class Acquisition(Protocol):
    """What the ``devices`` backend needs from a microscope.

    :mod:`napari_reflao.acquisition` provides the real implementation (UniMMCore devices from a
    config file); tests use a small stand-in that renders with the forward model.
    """

    def display(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        """Show excitation and detection coefficients (``(J,)``, radians) on the SLM halves."""

    def snap_stack(self) -> np.ndarray:
        """Snap the cameras: one focus stack ``(P, M, M)`` uint8."""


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
        Chunks re-rendered by a repair (``repair=True``), in order.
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


#: How the direct backend draws camera noise (a store resumes only with the same draws).
NOISE_DESCRIPTION = (
    "per sample: SeedSequence(seed, spawn_key=(index, NOISE_STREAM=0x6E6F6973)); "
    "standard normals from 16 random bits through normal_table"
)


def noise_rng(seed: int, index: int) -> np.random.Generator:
    """Camera-noise generator of sample ``index`` of a dataset with ``seed``.

    ``SeedSequence(seed, spawn_key=(index, NOISE_STREAM))``: independent of the recipe's
    generator of the same sample and of every other sample.
    """
    seq = np.random.SeedSequence(int(seed), spawn_key=(int(index), NOISE_STREAM))
    return np.random.default_rng(seq)


def _check_resume(path: Path, attrs: dict[str, Any], wanted: dict[str, Any]) -> None:
    have = {k: attrs.get(k) for k in _IDENTITY}
    name = first_difference(have, to_plain(wanted))
    if name is not None:
        raise ValueError(
            f"cannot resume {path}: its {name} is {lookup(have, name)!r} but "
            f"{lookup(to_plain(wanted), name)!r} was asked (a resumed dataset must be made the "
            "same way); pass overwrite=True to start a new dataset there"
        )


def iter_generate(
    path: str | Path,
    *,
    kind: str,
    n_samples: int,
    scale: float = DEFAULT_SCALE,
    seed: int = 0,
    n_modes: int = 28,
    coupling: float = 0.3,
    params: OpticalParams | None = None,
    imperfections: Imperfections | None = None,
    camera: CameraModel | None = None,
    sample: Sample | None = None,
    batch_size: int = 64,
    chunk_size: int | None = None,
    backend: str | None = None,
    acquisition: Acquisition | None = None,
    config: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    repair: bool = False,
    background_writes: bool = True,
) -> Generator[tuple[int, int], None, GenerationReport]:
    """Generate a dataset, yielding ``(n_done, n_total)`` after each chunk written.

    Same arguments as :func:`generate_dataset` (without ``progress``). The generator's return
    value (``StopIteration.value``) is the :class:`GenerationReport`. Closing it early (or an
    exception in the consumer) stops between chunks: everything yielded is on disk.
    """
    report: GenerationReport = yield from _generate(
        path, kind=kind, n_samples=n_samples, scale=scale, seed=seed, n_modes=n_modes,
        coupling=coupling, params=params, imperfections=imperfections, camera=camera,
        sample=sample, batch_size=batch_size, chunk_size=chunk_size, backend=backend,
        acquisition=acquisition, config=config, resume=resume, overwrite=overwrite,
        repair=repair, repair_only=False, background_writes=background_writes,
    )
    return report


def _generate(
    path: str | Path,
    *,
    kind: str,
    n_samples: int,
    scale: float,
    seed: int,
    n_modes: int,
    coupling: float,
    params: OpticalParams | None,
    imperfections: Imperfections | None,
    camera: CameraModel | None,
    sample: Sample | None,
    batch_size: int,
    chunk_size: int | None,
    backend: str | None,
    acquisition: Acquisition | None,
    config: str | Path | None,
    resume: bool,
    overwrite: bool,
    repair: bool,
    repair_only: bool,
    background_writes: bool,
) -> Generator[tuple[int, int], None, GenerationReport]:
    """:func:`iter_generate`; ``repair_only`` stops after the repair (:func:`repair_store`)."""
    if backend is None:
        backend = "direct" if acquisition is None else "devices"
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; allowed backends are {BACKENDS}")
    if backend == "direct" and acquisition is not None:
        raise ValueError("acquisition= is only used by backend='devices'")
    if backend == "devices" and acquisition is None:
        raise ValueError(
            "backend='devices' needs acquisition= (an object with display(exc_rad, det_rad) and "
            "snap_stack(), e.g. built from a config file by napari_reflao.acquisition)"
        )
    if backend == "devices" and any(x is not None for x in (params, imperfections, camera, sample)):
        raise ValueError(
            "params, imperfections, camera and sample describe the direct simulation; with "
            "backend='devices' the microscope (its config file) defines them"
        )
    if backend == "direct" and config is not None:
        raise ValueError("config= describes the devices of backend='devices'; not used by 'direct'")
    if resume and overwrite:
        raise ValueError("choose resume=True (continue the store) or overwrite=True (replace it)")
    if repair and not resume:
        raise ValueError(
            "repair=True re-renders the damaged chunks of an existing store: use it with "
            "resume=True (reflao simulate --resume --repair)"
        )
    n_samples = check_int(n_samples, "n_samples", 1)
    n_modes = check_int(n_modes, "n_modes", 2)
    batch_size = check_int(batch_size, "batch_size", 1)
    if chunk_size is not None:
        chunk_size = check_int(chunk_size, "chunk_size", 1)
    draw_modulations(kind, seed, 0, 0, n_modes, scale, coupling)  # validates kind, seed, scale...
    path = Path(path)

    model = None
    models: tuple[Any, ...] = ()
    metadata: dict[str, Any] = {"backend": backend}
    if backend == "direct":
        from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, Sample

        imp = imperfections if imperfections is not None else Imperfections.typical()
        # one model per render thread: a model's FFT work buffers are its own
        models = _render_models(lambda: ForwardModel(params, imp, n_modes, precision="single"))
        model = models[0]
        camera = camera if camera is not None else CameraModel()
        sample = sample if sample is not None else Sample()
        p = model.params
        image_shape: tuple[int, ...] | None = (p.n_planes, p.camera_size_px, p.camera_size_px)
        metadata.update(
            optics=model.describe(),
            camera=camera,
            sample=sample,
            config=None,
            config_sha256=None,
            noise=NOISE_DESCRIPTION,
            render_batch_size=batch_size,
        )
    else:
        cfg = None if config is None else Path(config)
        if cfg is not None and not cfg.is_file():
            raise ValueError(f"config file {cfg} does not exist")
        shape = getattr(acquisition, "stack_shape", None)
        image_shape = None if shape is None else tuple(int(s) for s in shape)
        describe = getattr(acquisition, "describe", None)
        metadata.update(
            optics=None,
            camera=None,
            sample=None,
            config=None if cfg is None else str(cfg.resolve()),
            config_sha256=None if cfg is None else sha256_file(cfg),
            acquisition=describe() if callable(describe) else type(acquisition).__name__,
        )

    def render(lo: int, coeffs: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """The focus stacks of samples ``lo, lo + 1, ...`` with coefficients ``coeffs``."""
        if model is not None:
            return _render_chunk(models, coeffs, lo, seed, batch_size, camera, sample)
        assert acquisition is not None
        return _snap_chunk(acquisition, coeffs, lo, shape, pending)

    t_start = time.perf_counter()
    resumed = resume and path.exists() and not _is_empty_dir(path)
    pending: dict[int, np.ndarray] = {}
    replacing = False  # an existing store is being replaced: the new one grows beside it
    target = path
    repaired_metadata: list[str] = []
    if resumed:
        if not _looks_like_our_store(path) and not _looks_damaged(path):
            raise ValueError(f"cannot resume {path}: it is not a napari-reflao dataset store")
        attrs = _root_attrs(path)  # damaged attributes: CorruptStoreError, nothing to resume
        wanted = {
            "kind": kind,
            "recipe": RECIPE,
            "scale": float(scale),
            "coupling": float(coupling),
            "seed": int(seed),
            "n_modes": n_modes,
            "image_shape": attrs["image_shape"] if image_shape is None else list(image_shape),
            **{k: metadata[k] for k in ("backend", "optics", "camera", "sample", "config_sha256")},
            "noise": metadata.get("noise"),
        }
        # the same way, before anything is written (a repair included)
        _check_resume(path, attrs, wanted)
        if chunk_size is not None and chunk_size != attrs["chunk_size"]:
            raise ValueError(
                f"cannot resume {path}: its chunk_size is {attrs['chunk_size']} but {chunk_size} "
                "was asked"
            )
        if repair:
            # array metadata depends only on the attributes: rebuild what was damaged, then
            # the chunks can be checked (and re-rendered below)
            repaired_metadata = damaged_array_metadata(path, attrs)
            for name in repaired_metadata:
                rewrite_array_metadata(path, attrs, name)
            store = _open(path, writable=True)
        else:
            store = open_store(path, writable=True)  # a lost chunk: CorruptStoreError
        store._grow(n_samples)
        if not repair_only:  # a repair alone records its own event
            event = {"event": "resumed", "time": _now(), "version": __version__,
                     "n_completed": len(store), "n_target": n_samples}
            store._set_attrs(history=[*store.attrs.get("history", []), event])
        created_here = False
    else:
        replacing = check_target(path, overwrite=overwrite)  # before the devices move
        if replacing:
            # nothing of the old store is removed until the new one has its first chunk
            target = _beside(path, "new")
            _remove_stale_beside(path)
        if image_shape is None:  # learn the stack shape from the first sample
            assert acquisition is not None
            c0 = draw_modulations(kind, seed, 0, 1, n_modes, scale, coupling).astype(np.float32)
            pending[0] = _snap(acquisition, c0[0], None)
            image_shape = pending[0].shape
        try:
            store = create_store(
                target,
                kind=kind,
                n_samples=n_samples,
                n_modes=n_modes,
                image_shape=image_shape,
                seed=seed,
                scale=scale,
                coupling=coupling,
                chunk_size=chunk_size if chunk_size is not None else DEFAULT_CHUNK_SIZE,
                metadata=metadata,
                overwrite=False,
            )
        except BaseException:
            if replacing:  # e.g. a full disk: the half-made sibling goes, the old store stays
                shutil.rmtree(target, ignore_errors=True)
            raise
        created_here = True

    start = len(store) if store.is_complete else store.next_chunk_start
    report = GenerationReport(
        path=path, kind=kind, backend=backend, n_samples=store.n_target,
        n_completed=len(store), start=start, resumed=resumed,
        repaired_metadata=repaired_metadata,
    )
    total = store.n_target
    writer = _ChunkWriter(store, background=background_writes)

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
        if repair:
            t0 = time.perf_counter()
            _repair_chunks(store, render, kind, seed, n_modes, scale, coupling, report)
            report.render_s += time.perf_counter() - t0
        yield len(store), total
        stop = start if repair_only else total
        for lo in range(start, stop, store.chunk_size):
            hi = min(lo + store.chunk_size, total)
            coeffs = draw_modulations(kind, seed, lo, hi - lo, n_modes, scale, coupling)
            coeffs = coeffs.astype(np.float32)  # what is stored is exactly what is shown
            t0 = time.perf_counter()
            images = render(lo, coeffs, store.image_shape)
            report.render_s += time.perf_counter() - t0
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
def _repair_chunks(
    store: DatasetStore,
    render: Callable[[int, np.ndarray, tuple[int, ...]], np.ndarray],
    kind: str,
    seed: int,
    n_modes: int,
    scale: float,
    coupling: float,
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
    c = store.chunk_size
    for k in check.bad_chunks():
        lo = k * c
        hi = min(lo + c, store.n_target)  # the whole chunk, counted or not: one file each
        counted_hi = min(hi, len(store))
        coeffs = draw_modulations(kind, seed, lo, hi - lo, n_modes, scale, coupling)
        coeffs = coeffs.astype(np.float32)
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
        report.n_repaired += counted_hi - lo
    for k in report.repaired_chunks:  # each decodes now, or the error names it
        store.read(*store.chunk_samples(k))
    if report.repaired_chunks or report.repaired_metadata:
        event = {"event": "repaired", "time": _now(), "version": __version__,
                 "chunks": list(report.repaired_chunks),
                 "metadata": list(report.repaired_metadata)}
        store._set_attrs(history=[*store.attrs.get("history", []), event])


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


def _render_chunk(
    models: tuple[Any, ...],
    coeffs: np.ndarray,
    first_index: int,
    seed: int,
    batch_size: int,
    camera: Any,
    sample: Any,
) -> np.ndarray:
    """Direct backend: one chunk of stacks; sample ``i`` has noise ``noise_rng(seed, i)``.

    The chunk is split between ``len(models)`` threads (one model each: a model's work buffers
    are its own), each rendering its share in batches of ``batch_size / len(models)``.
    numpy releases the GIL in the FFTs, products, noise draws and element-wise work, so the
    threads run side by side; every sample is computed the same way whichever thread has it.
    """
    p = models[0].params
    n = coeffs.shape[0]
    images = np.empty((n, p.n_planes, p.camera_size_px, p.camera_size_px), dtype=np.uint8)
    step = max(1, batch_size // len(models))

    def work(model: Any, lo: int, hi: int) -> None:
        for b in range(lo, hi, step):
            c = coeffs[b : min(b + step, hi)]
            intensity = model.intensity_stack(c[:, 0], c[:, 1], sample)
            # camera noise and 8 bits per sample, each from its own generator (neither the
            # batching nor the threads can change it); a 3-plane stack stays in cache
            for k in range(c.shape[0]):
                rng = noise_rng(seed, first_index + b + k)
                images[b + k] = model.render(intensity[k], camera, rng)

    edges = np.linspace(0, n, len(models) + 1).round().astype(int)
    # one BLAS thread per worker (process-wide while entered): threads that split a product
    # wait for a busy core, 10x slower beside a training job (docs/benchmarks.md)
    with one_blas_thread(), ThreadPoolExecutor(max_workers=len(models) - 1 or 1) as pool:
        others = [pool.submit(work, m, edges[i], edges[i + 1])
                  for i, m in enumerate(models[1:], start=1)]
        try:
            work(models[0], edges[0], edges[1])
        except BaseException:
            for f in others:  # let the other threads stop; report the first error
                f.exception()
            raise
        for f in others:
            f.result()  # re-raises what went wrong in another thread
    return images


def _render_models(make: Callable[[], Any], n_threads: int = 2) -> tuple[Any, ...]:
    """``n_threads`` models from ``make()``, each using one FFT worker (the threads are ours)."""
    models = tuple(make() for _ in range(n_threads))
    for m in models:
        m.fft_workers = 1
    return models


def _snap_chunk(
    acquisition: Acquisition,
    coeffs: np.ndarray,
    first_index: int,
    shape: tuple[int, ...],
    pending: dict[int, np.ndarray],
) -> np.ndarray:
    """Devices backend: the focus stacks of one chunk's samples (``pending``: snapped already).

    An acquisition with an ``acquire(pairs)`` method (``Microscope.acquire``: the next SLM
    frame is drawn while the current one settles) gets the chunk in one call; otherwise each
    sample is displayed and snapped in turn.
    """
    images = np.empty((coeffs.shape[0], *shape), dtype=np.uint8)
    todo = []
    for k in range(coeffs.shape[0]):
        if first_index + k in pending:  # snapped already, to learn the stack shape
            images[k] = pending.pop(first_index + k)
        else:
            todo.append(k)
    acquire = getattr(acquisition, "acquire", None)
    if not callable(acquire):
        for k in todo:
            images[k] = _snap(acquisition, coeffs[k], shape)
        return images
    pairs = [(coeffs[k, 0].astype(np.float64), coeffs[k, 1].astype(np.float64)) for k in todo]
    stacks = iter(acquire(pairs))
    n = 0
    try:
        for k, image in zip(todo, stacks):  # noqa: B905 - stacks may be longer; counted below
            images[k] = _checked_stack(image, shape)
            n += 1
    finally:
        close = getattr(stacks, "close", None)  # a generator: let it restore the devices
        if close is not None:
            close()
    if n != len(todo):
        raise ValueError(f"acquisition.acquire() gave {n} focus stacks for {len(todo)} samples")
    return images


def _snap(
    acquisition: Acquisition, coeffs: np.ndarray, shape: tuple[int, ...] | None
) -> np.ndarray:
    """Devices backend: display one sample's coefficients and snap its focus stack."""
    acquisition.display(coeffs[0].astype(np.float64), coeffs[1].astype(np.float64))
    return _checked_stack(acquisition.snap_stack(), shape)


def _checked_stack(stack: Any, shape: tuple[int, ...] | None) -> np.ndarray:
    image = np.asarray(stack)
    wrong_shape = image.ndim != 3 or (shape is not None and image.shape != tuple(shape))
    if image.dtype != np.uint8 or wrong_shape:
        want = "(P, M, M)" if shape is None else str(tuple(shape))
        raise ValueError(
            f"acquisition.snap_stack() must return a {want} uint8 focus stack, "
            f"got {image.shape} {image.dtype}"
        )
    return image


def generate_dataset(
    path: str | Path,
    *,
    kind: str,
    n_samples: int,
    scale: float = DEFAULT_SCALE,
    seed: int = 0,
    n_modes: int = 28,
    coupling: float = 0.3,
    params: OpticalParams | None = None,
    imperfections: Imperfections | None = None,
    camera: CameraModel | None = None,
    sample: Sample | None = None,
    batch_size: int = 64,
    chunk_size: int | None = None,
    backend: str | None = None,
    acquisition: Acquisition | None = None,
    config: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    repair: bool = False,
    background_writes: bool = True,
    progress: Callable[[int, int], Any] | None = None,
) -> GenerationReport:
    """Generate (or resume) a dataset of focus stacks and their SLM coefficients.

    Parameters
    ----------
    path
        Directory of the zarr store.
    kind
        Dataset kind, one of :data:`~napari_reflao.datasets.DATASET_KINDS`.
    n_samples
        Samples in the dataset (``>= 1``). Resuming with a larger number grows the store.
    scale
        Recipe scale factor (dimensionless); 1 is the paper's literal recipe (5.98 rad RMS per
        path for 28 modes), which needs ``pupil_size_px = 256``. Default 0.25.
    seed
        Dataset seed (integer ``>= 0``); sample ``i`` depends only on ``(seed, i)``.
    n_modes
        Zernike modes per path ``J`` (``Z_1 .. Z_J``).
    coupling
        Relative excitation/detection variation of ``kind="coupled"`` (0.3 = +/-30 %).
    params, imperfections, camera, sample
        Direct backend: optics (default :class:`~napari_reflao.optics.OpticalParams`),
        imperfections (default ``Imperfections.typical()``), camera (default
        ``CameraModel()``, noise on) and sample (default a mirror at focus, ``Sample()``).
    batch_size
        Direct backend: samples rendered per forward-model call (memory vs speed).
    chunk_size
        Samples per store chunk (one atomic append); default 128 for a new store, the
        store's own when resuming.
    backend
        ``"direct"`` (forward model) or ``"devices"`` (``acquisition``); default
        ``"devices"`` when ``acquisition`` is given, else ``"direct"``.
    acquisition
        Devices backend: an object with ``display(exc_rad, det_rad)`` and
        ``snap_stack() -> (P, M, M) uint8`` (see :class:`Acquisition`); optional
        ``stack_shape`` and ``describe()`` are used when present.
    config
        Devices backend: the Micro-Manager config file the acquisition was built from; its
        path and sha256 go into the store's attributes.
    resume
        Continue the store at ``path`` from its ``n_completed`` samples (start a new one if
        there is none). Every identity attribute (kind, recipe, scale, coupling, seed, modes,
        image shape, backend, optics, camera, sample, config hash) must match.
    overwrite
        Replace an existing store at ``path``. The new store is made beside the old one
        (``.<name>.new-<pid>`` in the same directory) and swapped in once its first chunk is
        counted: bad parameters, a first chunk that cannot be rendered or an interruption
        before then leave the old store untouched. From the swap on, ``path`` holds the new
        store, resumable like any other.
    repair
        With ``resume``: first check the whole store (:func:`verify_store`), rebuild damaged
        array metadata from the attributes and re-render exactly the damaged chunks from
        ``(seed, index)`` (only the damaged array of each), leaving every other file
        untouched; then continue as a resume. With the direct backend a repaired store is
        byte-identical to one never damaged.
    background_writes
        Compress and write each chunk on a background thread while the next one renders
        (chunks are still written and counted strictly in order).
    progress
        Called as ``progress(n_done, n_total)`` at the start and after every chunk (samples).

    Returns
    -------
    GenerationReport
        Counts and timings (seconds) of this run.

    Raises
    ------
    StoreExistsError
        ``path`` exists and neither ``resume`` nor ``overwrite`` is set.
    CorruptStoreError
        Resuming a damaged store without ``repair`` (the error names the damaged chunk and the
        repair), or damaged root attributes (nothing to repair from).
    ValueError
        Bad arguments, a resume that does not match the store (naming the attribute), or
        phases the pupil grid cannot sample.

    Notes
    -----
    Interrupting (``KeyboardInterrupt``, an exception, a killed process) keeps every chunk
    written before; the chunk in flight is either complete or not counted. Run again with
    ``resume=True`` to finish: the result is byte-identical to an uninterrupted run (direct
    backend).
    """
    gen = iter_generate(
        path, kind=kind, n_samples=n_samples, scale=scale, seed=seed, n_modes=n_modes,
        coupling=coupling, params=params, imperfections=imperfections, camera=camera,
        sample=sample, batch_size=batch_size, chunk_size=chunk_size, backend=backend,
        acquisition=acquisition, config=config, resume=resume, overwrite=overwrite,
        repair=repair, background_writes=background_writes,
    )
    return _drive(gen, progress)


def _drive(
    gen: Generator[tuple[int, int], None, GenerationReport],
    progress: Callable[[int, int], Any] | None,
) -> GenerationReport:
    """Run a generation generator to its end, reporting progress; its report."""
    while True:
        try:
            done, total = next(gen)
        except StopIteration as stop:
            report: GenerationReport = stop.value
            return report
        if progress is not None:
            try:
                progress(done, total)
            except BaseException:
                gen.close()
                raise


def repair_store(
    path: str | Path,
    *,
    acquisition: Acquisition | None = None,
    config: str | Path | None = None,
    background_writes: bool = True,
    progress: Callable[[int, int], Any] | None = None,
) -> GenerationReport:
    """Repair a damaged store from its own attributes, without finishing it.

    The generation arguments (kind, seed, scale, modes, optics, camera, sample, chunk size...)
    are read from the store; then, as :func:`generate_dataset` with ``resume=True,
    repair=True``: damaged array metadata is rebuilt, and exactly the damaged chunks are
    re-rendered from ``(seed, index)``. Samples not yet generated stay so (resume for that).

    Parameters
    ----------
    path
        The store.
    acquisition, config
        Devices backend only: the microscope to re-acquire on, and the config file the store
        was made with (default: the one it records; its SHA-256 must match). Re-acquired
        images have the same coefficients but new camera noise.
    background_writes
        As in :func:`generate_dataset` (unused by the repair itself, which writes inline).
    progress
        Called as ``progress(n_done, n_total)`` (samples counted, as a resume reports).

    Returns
    -------
    GenerationReport
        ``repaired_chunks``, ``n_repaired`` and ``repaired_metadata`` say what was redone.

    Raises
    ------
    CorruptStoreError
        The root attributes are damaged (nothing to rebuild the samples from).
    ValueError
        A devices store without ``acquisition``, or a store whose recorded optics this version
        cannot rebuild exactly (repair then with ``generate_dataset`` and the original
        arguments).
    """
    path = Path(path)
    attrs = _root_attrs(path)
    kwargs: dict[str, Any] = {
        "kind": attrs["kind"], "n_samples": attrs["n_target"], "scale": attrs["scale"],
        "seed": attrs["seed"], "n_modes": attrs["n_modes"], "coupling": attrs["coupling"],
        "chunk_size": attrs["chunk_size"],
    }
    backend = attrs.get("backend")
    if backend == "direct":
        kwargs.update(_direct_arguments(path, attrs))
    elif backend == "devices":
        if acquisition is None:
            recorded = attrs.get("config")
            raise ValueError(
                f"{path} was acquired on a microscope (backend 'devices', config {recorded}); "
                "pass acquisition= to re-acquire its damaged chunks (reflao simulate --backend "
                "devices --config CFG --resume --repair)"
            )
        if config is None and attrs.get("config"):
            config = attrs["config"]
        kwargs.update(acquisition=acquisition, config=config)
    else:
        raise ValueError(
            f"{path} records no generation backend ({backend!r}); repair it with "
            "generate_dataset(..., resume=True, repair=True) and the original arguments"
        )
    args: dict[str, Any] = {
        "params": None, "imperfections": None, "camera": None, "sample": None,
        "batch_size": 64, "acquisition": None, "config": None, **kwargs,
    }
    gen = _generate(
        path, **args, backend=backend, resume=True, overwrite=False, repair=True,
        repair_only=True, background_writes=background_writes,
    )
    return _drive(gen, progress)


def _direct_arguments(path: Path, attrs: dict[str, Any]) -> dict[str, Any]:
    """``params``, ``imperfections``, ``camera``, ``sample``, ``batch_size`` from a store.

    The resume's identity check then compares what these rebuild to with the attributes, so a
    store this version cannot rebuild exactly is refused, never re-rendered differently.
    """
    from napari_reflao.optics import (
        CameraModel,
        Imperfections,
        OpticalParams,
        Registration,
        Sample,
    )

    try:
        optics = from_plain(attrs["optics"])
        params = dict(optics["params"])
        params["defocus_planes_rad"] = tuple(params["defocus_planes_rad"])
        imp = dict(optics["imperfections"])
        for k in ("exc_registration", "det_registration"):
            imp[k] = Registration(**imp[k])
        sample = dict(from_plain(attrs["sample"]))
        sample["guide_star_um"] = tuple(sample["guide_star_um"])
        batch = attrs.get("render_batch_size", 64)
        return {
            "params": OpticalParams(**params),
            "imperfections": Imperfections(**imp),
            "camera": CameraModel(**from_plain(attrs["camera"])),
            "sample": Sample(**sample),
            "batch_size": batch if isinstance(batch, int) and batch >= 1 else 64,
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(
            f"cannot rebuild the optics of {path} from its attributes ({_one_line(exc, 80)}); "
            "repair it with generate_dataset(..., resume=True, repair=True) and the original "
            "arguments"
        ) from exc
