"""Stopping MMCore's notification thread, so a script that built a core exits cleanly."""

from __future__ import annotations

from typing import Any


def stop_notifications(core: Any) -> None:
    """Stop MMCore's notification thread of ``core`` (its events no longer reach Python).

    MMCore delivers device events to Python from a C++ thread. One still delivering while the
    interpreter finalises is torn down by the interpreter inside a C++ ``catch (...)``, which
    aborts the process ("FATAL: exception not rethrown", exit code 134) after all work is
    done. Unregistering the callback joins that thread first.
    """
    import pymmcore

    try:
        pymmcore.CMMCore.registerCallback(core, None)
    except Exception:  # pragma: no cover - a core without a callback slot
        pass


def stop_notifications_at_exit(core: Any) -> None:
    """Call :func:`stop_notifications` on ``core`` at interpreter exit (if it still lives)."""
    import atexit
    import weakref

    ref = weakref.ref(core)

    def stop() -> None:
        c = ref()
        if c is not None:
            stop_notifications(c)

    atexit.register(stop)
