"""Reading ahead: training batches read (or rendered) in a background thread.

Reading a store chunk or rendering a batch then overlaps the optimisation step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Iterator


class _Prefetcher:
    """Iterate ``source`` in a daemon thread, ``depth`` items ahead, in order.

    Exceptions of the source are re-raised in the consumer; closing the prefetcher (or
    dropping it) stops the thread after the item in flight.
    """

    _END = object()

    def __init__(self, source: Iterator[Any], depth: int) -> None:
        import queue
        import threading

        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._source = source
        self._thread = threading.Thread(target=self._run, daemon=True, name="reflao-prefetch")
        self._thread.start()

    def _run(self) -> None:
        import queue

        try:
            for item in self._source:
                while not self._stop.is_set():
                    try:
                        self._queue.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
            self._queue.put((self._END, None))
        except BaseException as exc:  # handed to the consumer
            self._queue.put((self._END, exc))

    def __iter__(self) -> _Prefetcher:
        return self

    def __next__(self) -> Any:
        item, exc = self._queue.get()
        if exc is not None:
            raise exc
        if item is self._END:
            raise StopIteration
        return item

    def close(self) -> None:
        """Stop the background thread."""
        self._stop.set()

    def __del__(self) -> None:
        self._stop.set()


def _prefetched(source: Iterator[Any], depth: int) -> Iterator[Any]:
    """The items of ``source``, read ``depth`` ahead in a thread (0: read by the consumer)."""
    if depth < 1:
        yield from source
        return
    pf = _Prefetcher(iter(source), depth)
    try:
        yield from pf
    finally:
        pf.close()
