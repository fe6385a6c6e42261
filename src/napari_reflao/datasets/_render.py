"""Where a generation's focus stacks come from: the forward model on threads, or a microscope.

The direct backend renders a chunk on two threads (one :class:`~napari_reflao.optics.ForwardModel`
each) with every sample's camera noise from its own generator, :func:`noise_rng`; the devices
backend displays and snaps each sample (or hands the chunk to ``acquisition.acquire``).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao._blas import one_blas_thread
from napari_reflao._util import sha256_file

if TYPE_CHECKING:
    from collections.abc import Callable

    from napari_reflao.datasets._request import Acquisition, _Request

__all__ = ["NOISE_STREAM", "noise_rng"]

NOISE_STREAM = 0x6E6F6973
"""Second spawn-key word of the camera-noise generators (keeps them apart from the recipe's)."""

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


class _Source:
    """The focus stacks of a checked request, and what the store records about their making.

    Attributes
    ----------
    metadata
        The store attributes of the backend: optics, camera, sample, config and its SHA-256...
    image_shape
        ``(P, M, M)`` of one stack, or ``None`` until :meth:`learn_shape` (a microscope that
        does not say its ``stack_shape``).
    pending
        Devices backend: stacks snapped already (sample 0, to learn the shape), by index.
    """

    def __init__(self, request: _Request) -> None:
        self.request = request
        self.models: tuple[Any, ...] = ()
        self.pending: dict[int, np.ndarray] = {}
        self.metadata: dict[str, Any] = {"backend": request.backend}
        self.image_shape: tuple[int, ...] | None
        if request.backend == "direct":
            from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, Sample

            imp = request.imperfections
            imp = imp if imp is not None else Imperfections.typical()
            # one model per render thread: a model's FFT work buffers are its own
            self.models = _render_models(
                lambda: ForwardModel(request.params, imp, request.n_modes, precision="single")
            )
            model = self.models[0]
            self.camera = request.camera if request.camera is not None else CameraModel()
            self.sample = request.sample if request.sample is not None else Sample()
            p = model.params
            self.image_shape = (p.n_planes, p.camera_size_px, p.camera_size_px)
            self.metadata.update(
                optics=model.describe(),
                camera=self.camera,
                sample=self.sample,
                config=None,
                config_sha256=None,
                noise=NOISE_DESCRIPTION,
                render_batch_size=request.batch_size,
            )
        else:
            acquisition = request.acquisition
            cfg = None if request.config is None else Path(request.config)
            if cfg is not None and not cfg.is_file():
                raise ValueError(f"config file {cfg} does not exist")
            shape = getattr(acquisition, "stack_shape", None)
            self.image_shape = None if shape is None else tuple(int(s) for s in shape)
            describe = getattr(acquisition, "describe", None)
            self.metadata.update(
                optics=None,
                camera=None,
                sample=None,
                config=None if cfg is None else str(cfg.resolve()),
                config_sha256=None if cfg is None else sha256_file(cfg),
                acquisition=describe() if callable(describe) else type(acquisition).__name__,
            )

    def learn_shape(self) -> tuple[int, ...]:
        """The stack shape; a microscope that does not say it snaps sample 0 (kept for later)."""
        if self.image_shape is None:
            acquisition = self.request.acquisition
            assert acquisition is not None
            self.pending[0] = _snap(acquisition, self.request.coefficients(0, 1)[0], None)
            self.image_shape = self.pending[0].shape
        return self.image_shape

    def render(self, lo: int, coeffs: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """The focus stacks of samples ``lo, lo + 1, ...`` with coefficients ``coeffs``."""
        r = self.request
        if self.models:
            return _render_chunk(self.models, coeffs, lo, r.seed, r.batch_size, self.camera,
                                 self.sample)
        assert r.acquisition is not None
        return _snap_chunk(r.acquisition, coeffs, lo, shape, self.pending)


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
    """``n_threads`` models from one ``make()``, each using one FFT worker (the threads are ours).

    The others are ``copy_for_thread()`` of the first: one set of constants (the SLM bases:
    ~230 MiB and 2 s at N = 512), a memo of work buffers each.
    """
    first = make()
    models = (first, *(first.copy_for_thread() for _ in range(n_threads - 1)))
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
