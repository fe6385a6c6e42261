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

import inspect
from pathlib import Path
from typing import TYPE_CHECKING, Any

from napari_reflao._util import from_plain
from napari_reflao.datasets._errors import _one_line
from napari_reflao.datasets._format import _root_attrs
from napari_reflao.datasets._render import NOISE_STREAM, noise_rng
from napari_reflao.datasets._request import (
    BACKENDS,
    DEFAULT_SCALE,
    Acquisition,
    _Request,
    generation_signature,
)
from napari_reflao.datasets._run import GenerationReport, run

if TYPE_CHECKING:
    from collections.abc import Callable, Generator

__all__ = [
    "BACKENDS",
    "DEFAULT_SCALE",
    "NOISE_STREAM",
    "Acquisition",
    "GenerationReport",
    "generate_dataset",
    "iter_generate",
    "noise_rng",
    "repair_store",
]


def iter_generate(
    path: str | Path, **arguments: Any
) -> Generator[tuple[int, int], None, GenerationReport]:
    """Generate a dataset, yielding ``(n_done, n_total)`` after each chunk written.

    Same arguments as :func:`generate_dataset` (without ``progress``). The generator's return
    value (``StopIteration.value``) is the :class:`GenerationReport`. Closing it early (or an
    exception in the consumer) stops between chunks: everything yielded is on disk. The store's
    write lock is held from the first ``next`` until the generator ends or is closed.
    """
    report: GenerationReport = yield from run(path, _Request(**arguments))
    return report


def generate_dataset(
    path: str | Path,
    *,
    progress: Callable[[int, int], Any] | None = None,
    **arguments: Any,
) -> GenerationReport:
    """Generate (or resume) a dataset of focus stacks and their SLM coefficients.

    Parameters
    ----------
    path
        Directory of the zarr store.
    **arguments
        The keywords that follow, from ``kind`` to ``background_writes`` (``kind`` and
        ``n_samples`` are required): the one list :func:`iter_generate` takes too.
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
    draw
        How each sample's strength (RMS wavefront, radians) and spectrum are drawn
        (:class:`~napari_reflao.datasets.Draw`, recorded as the store's ``draw`` attribute);
        default ``None``, the recipe at ``scale``. With a range draw the direct backend checks
        every sample's phase steps on the pupil grid before rendering the first, and refuses
        naming the grid that samples them all
        (:class:`~napari_reflao.optics.PhaseStepError`).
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
        there is none). Every identity attribute (kind, recipe, scale, coupling, draw, seed, modes,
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
    scheduler
        Direct backend: render the chunks on Dask workers instead of in this process
        (``pip install "napari-reflao[dask]"``): ``"local"`` or ``"local:N"`` (a
        ``distributed.LocalCluster`` of one worker process per two cores, each rendering on
        two threads, or of ``N``), a scheduler address (``"tcp://HOST:8786"``), or a
        ``distributed.Client``. Default ``None``: here.
        The workers render, this process writes every chunk, in order: the store is
        byte-identical to one rendered here, a worker that dies costs only the chunk it was
        rendering (Dask runs it again elsewhere), and the workers never open the store (no
        shared file system needed). See docs/datasets.md, "Several processes or machines".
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
    StoreLockedError
        Another run is writing the store (every run holds the lock file ``.<name>.lock``
        beside it while it writes); the message names that run's pid, host and start time.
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
    return _drive(run(path, _Request(**arguments)), progress)


_PROGRESS = inspect.Parameter(
    "progress", inspect.Parameter.KEYWORD_ONLY, default=None,
    annotation="Callable[[int, int], Any] | None",
)
iter_generate.__signature__ = generation_signature()  # type: ignore[attr-defined]
generate_dataset.__signature__ = generation_signature(_PROGRESS)  # type: ignore[attr-defined]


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
    scheduler: Any = None,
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
    scheduler
        Direct backend: re-render the damaged chunks on Dask workers, as in
        :func:`generate_dataset`.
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
    if attrs.get("draw") is not None:
        from napari_reflao.datasets._recipes import Draw

        kwargs["draw"] = Draw.from_plain(attrs["draw"])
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
    request = _Request(**kwargs, backend=backend, resume=True, repair=True,
                       background_writes=background_writes, scheduler=scheduler)
    return _drive(run(path, request, repair_only=True), progress)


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
