"""A generation's chunks rendered on Dask workers (``scheduler=``, ``simulate --scheduler``).

Workers render, the client writes. Each chunk is one task, ``_render_task(request, lo,
coefficients)``: the worker rebuilds the run's renderer from the request (once per worker and
run) and returns the chunk's ``(n, P, M, M)`` uint8 stacks; the client writes them through the
same :class:`~napari_reflao.datasets.DatasetStore` as a serial run, in order, holding the
store's lock. So:

- a store made on Dask is byte-identical to a serial one (the same coefficients, computed on the
  client, the same renderer on the worker, and one writer);
- a worker that dies loses only the chunk it was rendering (the scheduler runs the task again
  on another worker); a client that dies loses the chunks not yet written, and ``resume``
  completes them;
- the workers never open the store, so workers on other machines need no access to its file
  system: only the same napari-reflao and numpy (checked in every task, since a different
  numpy may round differently).

Dask is optional: ``pip install "napari-reflao[dask]"``.
"""

from __future__ import annotations

import contextlib
import hashlib
import pickle
import re
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from napari_reflao.datasets._request import _Request

__all__ = ["SCHEDULER_HELP", "DaskMissingError", "dask_client", "parse_scheduler"]

SCHEDULER_HELP = 'pip install "napari-reflao[dask]"'


class DaskMissingError(ImportError, ValueError):
    """``scheduler=`` was asked but dask.distributed is not installed.

    A ``ValueError`` too: bad input, one line and exit 2 in the CLI.
    """

_LOCAL = re.compile(r"local(?::(\d+))?")


def _distributed() -> Any:
    """``dask.distributed``, or a one-line error saying how to install it."""
    try:
        import distributed
    except ImportError as exc:
        raise DaskMissingError(
            f"rendering on Dask (--scheduler) needs dask and distributed: {SCHEDULER_HELP}"
        ) from exc
    return distributed


def parse_scheduler(scheduler: Any) -> tuple[str, Any]:
    """What ``scheduler`` names: ``("local", n)``, ``("address", str)`` or ``("client", c)``.

    Parameters
    ----------
    scheduler
        ``"local"`` (a local cluster of one worker process per two cores: each renders on
        two threads), ``"local:N"`` (``N >= 1`` worker processes), a scheduler address
        (``"tcp://HOST:PORT"``, any protocol Dask knows: ``tls://``, ``ws://``,
        ``inproc://``...), or a ``distributed.Client`` (used as it is, not closed).

    Raises
    ------
    ValueError
        Anything else (one line naming the forms).
    """
    if isinstance(scheduler, str):
        text = scheduler.strip()
        m = _LOCAL.fullmatch(text)
        if m:
            n = None if m.group(1) is None else int(m.group(1))
            if n is not None and n < 1:
                raise ValueError(f"scheduler {scheduler!r}: local:N needs N >= 1 workers")
            return "local", n
        if re.fullmatch(r"[a-z][a-z0-9+.-]*://\S+", text):
            return "address", text
    elif type(scheduler).__name__ == "Client" and hasattr(scheduler, "submit"):
        return "client", scheduler
    raise ValueError(
        f"scheduler must be 'local', 'local:N' (N worker processes) or a Dask scheduler address "
        f"such as tcp://HOST:8786, got {scheduler!r}"
    )


@contextlib.contextmanager
def dask_client(scheduler: Any) -> Iterator[Any]:
    """A ``distributed.Client`` for ``scheduler`` (see :func:`parse_scheduler`), closed after.

    A local cluster gets one thread per worker process (each task renders on two threads of
    its own, as a serial run does) and is shut down on exit. An address is connected to (10 s
    to answer); a given client is used and left open.
    """
    form, value = parse_scheduler(scheduler)
    if form == "client":
        yield value
        return
    distributed = _distributed()
    if form == "local":
        import os

        # each task renders on two threads: one worker process per two cores fills them
        n = value if value is not None else max(1, (os.cpu_count() or 1) // 2)
        # dashboard on a free port: the scheduler's HTTP server takes 8787 otherwise, and a
        # second cluster on the machine would warn
        cluster = distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
            silence_logs=50,
        )
        try:
            client = distributed.Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()
        return
    try:
        client = distributed.Client(value, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ValueError(
            f"cannot reach the Dask scheduler at {value} ({type(exc).__name__}: {exc}); start "
            "one with `dask scheduler` (docs/datasets.md, 'Several processes or machines')"
        ) from None
    try:
        yield client
    finally:
        client.close()


def _versions() -> tuple[str, str]:
    from napari_reflao import __version__

    return __version__, np.__version__


# ----------------------------------------------------------------------------- worker side
_local = threading.local()  # per worker thread: its run's renderer (a model is one thread's)


def _worker_source(digest: str, request: _Request) -> Any:
    """The renderer of run ``digest`` for this worker thread, made on its first chunk.

    One per thread, not per process: a :class:`~napari_reflao.optics.ForwardModel`'s work
    buffers are its own, so two threads of one worker (``dask worker --nthreads 2``, or
    in-process workers) must not share one.
    """
    from napari_reflao.datasets._render import _Source

    cached = getattr(_local, "source", None)
    if cached is None or cached[0] != digest:
        _local.source = cached = (digest, _Source(request))  # the previous run's models go
    return cached[1]


_malloc_tuned = False


def _undo_dask_malloc_trim() -> None:
    """Give glibc's malloc back its own thresholds where Dask's nanny set a trim threshold.

    A nanny starts each worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (so that freed memory goes
    back to the system). Setting it also fixes glibc's mmap threshold at 128 KiB, so every
    large numpy temporary of the forward model is mapped and unmapped afresh, page faults and
    all: a chunk rendered twice as slowly (0.6-0.7 s -> 1.3-1.8 s for 64 stacks at the default
    optics, measured 2026-12-23). ``mallopt`` sets the thresholds glibc's own rule grows to (32
    MiB for mmap, twice that for trimming); memory is still given back, in larger pieces.
    Once per process; nothing where the variable is unset or the C library is not glibc.
    """
    global _malloc_tuned
    if _malloc_tuned:
        return
    _malloc_tuned = True
    import os

    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
        libc.mallopt(m_mmap_threshold, 32 * 2**20)
        libc.mallopt(m_trim_threshold, 64 * 2**20)
    except (OSError, AttributeError):  # not glibc: its malloc is its own business
        pass


def _render_task(
    digest: str,
    request: _Request,
    lo: int,
    coefficients: np.ndarray,
    shape: tuple[int, ...],
    versions: tuple[str, str],
) -> np.ndarray:
    """One chunk on a worker: the stacks of samples ``lo ..`` with these coefficients (rad)."""
    mine = _versions()
    if mine != versions:
        import socket

        raise ValueError(
            f"Dask worker on {socket.gethostname()} runs napari-reflao {mine[0]} with numpy "
            f"{mine[1]}, the client napari-reflao {versions[0]} with numpy {versions[1]}: "
            "install the same versions on every worker (samples must be byte-identical)"
        )
    _undo_dask_malloc_trim()
    source = _worker_source(digest, request)
    images: np.ndarray = source.render(lo, coefficients, shape)
    return images


# ----------------------------------------------------------------------------- client side
class DaskRenderer:
    """Chunks rendered on a Dask cluster, handed back to the client in order.

    Parameters
    ----------
    client
        A ``distributed.Client``.
    request
        The checked request (direct backend).
    window
        Chunks in flight at once (submitted and not yet written): bounds the memory the
        results take on the workers and what a killed client loses. Default twice the workers
        (at least 4).
    """

    def __init__(self, client: Any, request: _Request, window: int | None = None) -> None:
        from dataclasses import replace

        self.client = client
        self.request = replace(request, scheduler=None)  # what a worker needs, picklable
        payload = pickle.dumps(self.request, protocol=pickle.HIGHEST_PROTOCOL)
        self.digest = hashlib.sha256(payload).hexdigest()[:16] + f"-{time.time_ns()}"
        if window is None:
            try:
                n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            except TypeError:  # an older distributed without n_workers=
                n_workers = len(client.scheduler_info().get("workers", {}))
            window = max(4, 2 * n_workers)
        self.window = window
        self._versions = _versions()

    def _submit(self, lo: int, coefficients: np.ndarray, shape: tuple[int, ...]) -> Any:
        return self.client.submit(
            _render_task, self.digest, self.request, lo, coefficients, tuple(shape),
            self._versions, pure=False, key=f"reflao-chunk-{self.digest}-{lo}",
        )

    def render(self, lo: int, coefficients: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """One chunk, rendered on a worker (the repair's renderer)."""
        return _result(self._submit(lo, coefficients, shape), lo)

    def chunks(
        self,
        starts: range,
        coefficients: Callable[[int, int], np.ndarray],
        total: int,
        shape: tuple[int, ...],
    ) -> Iterator[tuple[int, np.ndarray, np.ndarray, float]]:
        """``(lo, coefficients, images, seconds waited)`` of each chunk of ``starts``, in order.

        Up to :attr:`window` chunks are submitted ahead of the one being waited for.
        """
        size = starts.step
        todo = iter(starts)
        flying: deque[tuple[int, np.ndarray, Any]] = deque()

        def fill() -> None:
            while len(flying) < self.window:
                lo = next(todo, None)
                if lo is None:
                    return
                c = coefficients(lo, min(lo + size, total) - lo)
                flying.append((lo, c, self._submit(lo, c, shape)))

        try:
            fill()
            while flying:
                lo, c, future = flying.popleft()
                t = time.perf_counter()
                images = _result(future, lo)
                waited = time.perf_counter() - t
                fill()
                yield lo, c, images, waited
        finally:
            for _, _, future in flying:  # stopped early: let the cluster drop the rest
                with contextlib.suppress(Exception):
                    future.cancel()


def _result(future: Any, lo: int) -> np.ndarray:
    """A chunk task's stacks; a task that failed for good becomes a one-line error."""
    try:
        images: np.ndarray = future.result()
    except (ValueError, RuntimeError, MemoryError):  # the task's own error: as it is
        raise
    except Exception as exc:
        if type(exc).__name__ == "KilledWorker":
            raise ValueError(
                f"the chunk at sample {lo} killed every Dask worker that tried it ({exc}); the "
                "chunks before it are kept: fix the workers (memory?) and resume"
            ) from exc
        raise
    return images
