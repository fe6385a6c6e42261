"""One writer at a time per store: an advisory lock file beside the store.

Every run that writes a store (create, resume, repair, overwrite, with or without Dask) holds an
exclusive ``fcntl.flock`` on ``.<name>.lock`` in the store's directory for as long as it writes.
The lock lies *beside* the store, not inside it: it then covers the creation of a store that
does not exist yet, and an overwrite's swap (which renames the store directory, and would carry
a lock inside it away). The file holds the holder's pid, host, start time and command as JSON,
so a refused run names the other. It is never deleted (deleting a lock file that another
process is waiting on would give two holders two different files).

A lock taken with ``flock`` is released by the kernel when its holder dies, so a killed run never
leaves a lock behind. What can still hold a lock whose recorded holder is dead is a process the
holder started that inherited the open file; that case is named as such ("no longer running").
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Iterator

__all__ = ["StoreLockedError", "lock_path", "store_lock"]


class StoreLockedError(ValueError):
    """Another run is writing the store (its lock file names the holder)."""


def lock_path(path: str | Path) -> Path:
    """The lock file of the store at ``path``: ``.<name>.lock`` in the same directory.

    Symbolic links are resolved first, so two spellings of one store share one lock.
    """
    real = Path(os.path.realpath(Path(path)))
    return real.parent / f".{real.name}.lock"


def _holder_text(file: Path) -> str:
    """Who holds ``file``, in words, from what the holder wrote into it."""
    info: dict[str, object] = {}
    for _ in range(20):  # the holder writes its details right after locking: give it 0.2 s
        try:
            text = file.read_text(encoding="utf-8")
            info = json.loads(text) if text.strip() else {}
        except (OSError, ValueError):
            info = {}
        if isinstance(info, dict) and "pid" in info:
            break
        time.sleep(0.01)
    if not isinstance(info, dict) or "pid" not in info:
        return "another process (it has not written its details yet)"
    pid, host = info.get("pid"), info.get("host")
    since = info.get("started", "?")
    who = f"process {pid} on host {host}, started {since}"
    if info.get("command"):
        who += f" ({info['command']})"
    if host == socket.gethostname() and isinstance(pid, int) and not _alive(pid):
        who += (
            f"; process {pid} is no longer running, so a process it started still holds the "
            f"lock: find it with `fuser {file}` and stop it"
        )
    return who


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, not ours to signal
        return True
    return True


@contextlib.contextmanager
def store_lock(path: str | Path, *, what: str = "") -> Iterator[Path]:
    """Hold the store's write lock for the ``with`` block; yields the lock file.

    Parameters
    ----------
    path
        The store (it need not exist yet; missing parent directories are made).
    what
        A few words of what this run does (recorded for a refused run's message).

    Raises
    ------
    StoreLockedError
        Another process holds the lock: the message names it (pid, host, start time,
        command) and the lock file. A ``ValueError``: one line, exit 2 in the CLI.
    ValueError
        The lock file cannot be made (e.g. a read-only directory), or the file system does
        not support locks.
    """
    import fcntl

    file = lock_path(path)
    store = Path(path)
    try:
        file.parent.mkdir(parents=True, exist_ok=True)  # as creating the store would
        fd = os.open(file, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as exc:
        raise ValueError(
            f"cannot make the lock file {file} of {store} ({exc.strerror or exc}): the "
            "directory that holds the store must be writable"
        ) from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StoreLockedError(
                    f"{store} is being written by {_holder_text(file)}: one writer at a time "
                    f"(lock {file}); wait for it to finish, then resume"
                ) from None
            raise ValueError(
                f"cannot lock {file} ({exc.strerror or exc}): the file system of {store} "
                "does not support file locks"
            ) from exc
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": what or " ".join(os.path.basename(a) if i == 0 else a
                                        for i, a in enumerate(sys.argv))[:300],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        try:
            yield file
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # a later reader finds no holder named
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
