"""How much memory a forward model needs, and how much this machine has free.

A model refuses, before allocating anything, a grid that would not fit: the estimate is made
from the sizes alone, and the error says the largest ``pupil_size_px`` that fits.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from napari_reflao.optics.parameters import Imperfections, OpticalParams

__all__ = ["InsufficientMemoryError", "available_memory_bytes"]


class InsufficientMemoryError(MemoryError, ValueError):
    """A forward model whose grids would not fit in the memory this machine has free.

    A :class:`MemoryError` (it is one, only raised before allocating) and a :class:`ValueError`
    (bad input for this machine: ``except ValueError`` of a caller that reports bad input
    catches it too). Raised by :class:`ForwardModel` before anything is allocated.
    """


def available_memory_bytes() -> int | None:
    """Memory this process could still allocate, bytes; ``None`` where it cannot be told.

    Linux: ``MemAvailable`` of ``/proc/meminfo`` (free memory plus the reclaimable caches),
    bounded by a cgroup v2 limit (``/sys/fs/cgroup/memory.max`` minus ``memory.current``, a
    container's); elsewhere the free physical pages (``os.sysconf``).
    """
    import os

    avail: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, OSError, ValueError):
            return None
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            used = int(f.read().strip())
        if limit != "max":
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return avail


def _estimate_memory_bytes(
    params: OpticalParams,
    imperfections: Imperfections,
    n_modes: int,
    batch: int = 1,
    copy_bytes: int = 0,
) -> int:
    """Peak memory (bytes) of a forward model: its constants, then ``batch`` stacks at once.

    Fitted to tracemalloc peaks (N = 256, 512; within ~10 %): building the model holds each
    SLM basis (``J`` float64 maps, the excitation one on the beam grid ``(beam_fill N)^2`` when
    off-conjugate) plus one transient copy and a few pupil maps; rendering holds about
    ``8 + 17 B`` complex128 pupil-sized arrays (fields, FFT buffers, layer propagation) and the
    camera outputs. ``copy_bytes`` per pixel and mode: backend copies of the bases (torch,
    single precision).
    """
    n2 = float(params.pupil_size_px) ** 2
    j = int(n_modes)
    exc_area = n2
    if imperfections.exc_slm_offset_mm != 0.0:
        exc_area = (min(2.0, imperfections.beam_fill) * params.pupil_size_px) ** 2
    bases = 8 * (j * (n2 + exc_area) + j * n2 + 4 * n2) + copy_bytes * j * (n2 + exc_area)
    p, m = params.n_planes, params.camera_size_px
    cameras = 3 * 16 * params.pupil_size_px * p * m + batch * 3 * p * m * m * 8
    working = 16 * n2 * (8 + 17 * batch)
    return int(bases + cameras + working)


def _format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n:.0f} B"
        n /= 1024
    raise AssertionError  # pragma: no cover


def check_memory_fits(
    params: OpticalParams, imperfections: Imperfections, n_modes: int, copy_bytes: int
) -> None:
    """Refuse, before allocating, a model that cannot fit in the free memory.

    Raises :class:`InsufficientMemoryError` with the estimate (bytes) and the largest
    ``pupil_size_px`` that fits, when the model and one stack need more than is free.
    """
    need = _estimate_memory_bytes(params, imperfections, n_modes, 1, copy_bytes)
    avail = available_memory_bytes()
    if avail is None or need <= avail:
        return
    n = params.pupil_size_px
    fit = 0
    lo, hi = 8, n // 2  # half-sizes: pupil_size_px is even
    while lo <= hi:
        mid = (lo + hi) // 2
        try:
            trial = params.with_(pupil_size_px=2 * mid)
        except ValueError:  # a camera field the smaller grid cannot hold
            lo = mid + 1
            continue
        size = _estimate_memory_bytes(trial, imperfections, n_modes, 1, copy_bytes)
        if size <= avail:
            fit, lo = 2 * mid, mid + 1
        else:
            hi = mid - 1
    advice = (
        f"use pupil_size_px (--pupil-size) <= {fit}"
        if fit
        else "free some memory or use a smaller camera_size_px (--camera-size)"
    )
    raise InsufficientMemoryError(
        f"pupil grid {n} px needs ~{_format_bytes(need)} ({n_modes} modes), this "
        f"machine has {_format_bytes(avail)} free: {advice}"
    )
