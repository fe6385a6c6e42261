"""The arithmetic of the training passes: float32, or bfloat16 autocast (mixed precision).

Under bfloat16 only the forward pass's convolutions and dense layers run in bfloat16; the
weights, the optimiser state, the loss and validation stay float32.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from collections.abc import Callable


def _bf16_is_native(device: torch.device) -> bool:
    """Whether ``device`` has bfloat16 arithmetic in hardware (else autocast emulates it)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        native = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
        return bool(torch.backends.mkldnn.is_available() and native())
    return True  # mps and others: let torch decide


def _autocast(
    precision: str, device: torch.device, *, stacklevel: int
) -> Callable[[], contextlib.AbstractContextManager[Any]]:
    """A factory of the context the training forward pass runs in (``precision`` on ``device``).

    Warns (``RuntimeWarning``) when bfloat16 would be emulated, hence slower than float32;
    ``stacklevel`` counts from the caller, as in :func:`warnings.warn`.
    """
    if precision != "bfloat16":
        return contextlib.nullcontext
    if not _bf16_is_native(device):
        warnings.warn(
            f"precision='bfloat16' on {device}, which has no native bfloat16 arithmetic: "
            "training will be slower than in float32", RuntimeWarning, stacklevel=stacklevel + 1,
        )
    return functools.partial(torch.autocast, device.type, dtype=torch.bfloat16)
