"""Run small matrix products on one BLAS thread.

numpy's OpenBLAS splits every product above a small size over all cores. For the products of
one simulated stack or one SLM half (a few hundred rows) the split costs more than it saves, and
on a busy machine -- a training job, napari drawing, the other half of an SLM frame on the
second core -- a thread that waits for a core makes the product 5-15 times slower (measured:
a (192, 128) @ (128, 576) complex product 2.1 ms on one thread, 15 ms on two beside a training
job). :func:`one_blas_thread` limits BLAS to one thread while it is entered.

The limit is process-wide (BLAS has one thread count), so entries from several threads are
counted: the first sets one thread, the last restores what was there before. Where work is
worth splitting (dataset generation) it is split between our own threads, each running its own
products on one BLAS thread (docs/design-notes.md, "Threads").
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Iterator

__all__ = ["one_blas_thread"]

_LOCK = threading.Lock()
_depth = 0
_limiter: Any = None
_controller: Any = None


def _blas() -> Any:
    """The BLAS libraries of this process, by threadpoolctl (scanned once, after numpy/scipy)."""
    global _controller
    if _controller is None:
        import numpy  # noqa: F401  - load the BLAS libraries before the scan
        import scipy.linalg  # noqa: F401
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController().select(user_api="blas")
    return _controller


def _take_control() -> None:
    """Let this thread set OpenBLAS limits.

    threadpoolctl (3.8 here) lets only one Python thread (the first to set a limit) change a
    pthreads OpenBLAS; entries here are serialised by ``_LOCK``, so taking control is safe.
    """
    from threadpoolctl import OpenBLASController

    clear = getattr(OpenBLASController, "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Limit numpy/scipy BLAS to one thread inside the block (nestable, thread-safe)."""
    global _depth, _limiter
    with _LOCK:
        if _depth == 0:
            blas = _blas()
            _take_control()
            _limiter = blas.limit(limits=1)
        _depth += 1
    try:
        yield
    finally:
        with _LOCK:
            _depth -= 1
            if _depth == 0:
                _take_control()
                _limiter.restore_original_limits()
                _limiter = None
