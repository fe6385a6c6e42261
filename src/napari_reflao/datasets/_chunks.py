"""The chunk files of a store: their keys, a cheap check of each, and zarr's loose ends.

A counted chunk must have its file (the store writes even an all-fill chunk), so a missing or
truncated file always means lost data; one ``stat`` finds it, without reading the chunk.
"""

from __future__ import annotations

import os
import stat
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pathlib import Path


def _settle_zarr(timeout_s: float = 10.0) -> None:
    """Let zarr's event loop finish the reads that a failed read left in flight.

    zarr gathers a read's chunk tasks on its own event-loop thread; when one fails, the others
    are still pending, and a process that exits right after the error (a CLI) destroys them:
    a flood of ``Task was destroyed but it is pending!`` on stderr. Waiting for them (a few
    milliseconds) keeps a failed read's shutdown clean. Best effort: never hides the real error.
    """
    import asyncio

    try:
        from zarr.core.sync import sync
    except ImportError:  # pragma: no cover - zarr layout changed; nothing to settle then
        return

    async def others_done() -> None:
        me = asyncio.current_task()
        pending = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=timeout_s)

    try:
        sync(others_done())
    except Exception:  # the caller raises the error that matters
        pass


def _chunk_key_template(name: str, array: Any) -> str:
    """``str.format`` template of an array's chunk keys in the store: ``images/c/{}/0/0/0``.

    Made once per array from zarr's own key encoding (checking a 100 000-sample store then
    costs one ``stat`` per chunk, not a call into zarr as well).
    """
    mark = 987654321
    coords = (mark, 0, 0, 0) if name == "images" else (mark, 0, 0)
    key = array.metadata.encode_chunk_key(coords)
    return f"{name}/{key.replace('{', '{{').replace('}', '}}').replace(str(mark), '{}', 1)}"


def _chunk_key(name: str, array: Any, k: int) -> str:
    """Key of chunk ``k`` of an array, relative to the store: ``images/c/1/0/0/0``."""
    return _chunk_key_template(name, array).format(k)


def _min_chunk_bytes(name: str, chunk_size: int) -> int:
    """Smallest possible size of a chunk file: an image shard's index, one coefficient byte."""
    # a shard ends with its index: (offset, length) as two uint64 per inner chunk, then a crc32c
    return 16 * chunk_size + 4 if name == "images" else 1


def _chunk_file_problem(file: str | Path, name: str, chunk_size: int) -> str | None:
    """Cheap check of one chunk file (one ``stat``): ``None`` when present and big enough."""
    try:
        st = os.stat(file)
    except (FileNotFoundError, NotADirectoryError):
        return "is missing"
    if not stat.S_ISREG(st.st_mode):
        return "is not a file"
    least = _min_chunk_bytes(name, chunk_size)
    if st.st_size < least:
        return f"is truncated ({st.st_size} bytes; a complete one has at least {least})"
    return None
