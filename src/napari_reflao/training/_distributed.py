"""Distributed data parallel training (``torchrun``): the process group and its collectives.

Every helper is a no-op in a single process, so the loop reads the same either way.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import nn


@dataclass
class _Dist:
    """Where this process stands in the run (one process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    created: bool = False
    backend: str | None = None

    @property
    def active(self) -> bool:
        return self.world_size > 1


def _init_distributed(device_pref: str | None) -> _Dist:
    """Join the process group ``torchrun`` describes (``WORLD_SIZE`` > 1), unless joined already."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    created = False
    if world > 1 and not dist.is_initialized():
        wants_cuda = device_pref is None or device_pref.startswith("cuda")
        use_cuda = torch.cuda.is_available() and wants_cuda
        if use_cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl" if use_cuda else "gloo")
        created = True
    if dist.is_available() and dist.is_initialized():
        return _Dist(
            dist.get_rank(), dist.get_world_size(), local_rank, created, dist.get_backend()
        )
    return _Dist()


def _pick_device(pref: str | None, d: _Dist) -> torch.device:
    """The training device: ``pref``, else CUDA if available; bare ``"cuda"``: this rank's GPU."""
    if pref is not None:
        dev = torch.device(pref)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", d.local_rank)
        return dev
    if torch.cuda.is_available():
        return torch.device("cuda", d.local_rank)
    return torch.device("cpu")


def _all_sum(values: list[float], d: _Dist, device: torch.device) -> list[float]:
    """Each of ``values`` summed over all processes (float64; NCCL reduces on the GPU)."""
    if not d.active:
        return values
    import torch.distributed as dist

    dev = device if d.backend == "nccl" else torch.device("cpu")
    t = torch.tensor(values, dtype=torch.float64, device=dev)
    dist.all_reduce(t)
    return [float(v) for v in t.cpu()]


def _barrier(d: _Dist) -> None:
    if d.active:
        import torch.distributed as dist

        dist.barrier()


def _sync_buffers(model: nn.Module, d: _Dist) -> None:
    """Give every process the buffers (batch-norm statistics) of rank 0.

    DDP does so before each forward pass; after the last step of an epoch they differ.
    """
    if not d.active:
        return
    import torch.distributed as dist

    for b in model.buffers():
        dist.broadcast(b, src=0)


def _shutdown_distributed(d: _Dist) -> None:
    """Leave the process group if :func:`_init_distributed` created it."""
    if d.created:
        import torch.distributed as dist

        dist.destroy_process_group()
