"""What the network learns and is judged by: its targets, the loss and the validation MAE.

Piston is not a degree of freedom: the loss and every MAE leave the ``Z1`` column of each
output path out and average over ``Z2..ZJ`` (radians).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from napari_reflao.network import normalise_input
from napari_reflao.training._distributed import _all_sum

if TYPE_CHECKING:
    from torch import nn

    from napari_reflao.network import ModelSpec
    from napari_reflao.training._distributed import _Dist
    from napari_reflao.training._sources import DataSource


def output_targets(coefficients: torch.Tensor, spec: ModelSpec) -> torch.Tensor:
    """Network targets ``(B, len(outputs) * J)`` from ``(B, 2, J)`` coefficients (radians)."""
    rows = [("exc", "det").index(o) for o in spec.outputs]
    return coefficients[:, rows, :].reshape(coefficients.shape[0], -1)


def _mode_mask(spec: ModelSpec, device: torch.device) -> torch.Tensor:
    """1 for the Z2..ZJ columns of every output path, 0 for piston."""
    m = torch.ones(len(spec.outputs), spec.n_modes, device=device)
    m[:, 0] = 0.0
    return m.reshape(-1)



def _loss(
    pred: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, mask_sum: float, kind: str
) -> torch.Tensor:
    """The batch's mean error per mode of ``mask``: MAE (rad) or, ``kind="mse"``, MSE (rad^2).

    Computed in float32 whatever the precision of ``pred``.
    """
    diff = pred.float() - y
    per = diff.abs() if kind == "mae" else diff.square()
    return (per * mask).sum() / (mask_sum * diff.shape[0])


def _validate(
    model: nn.Module, data: DataSource, spec: ModelSpec, batch_size: int, d: _Dist,
    device: torch.device,
) -> tuple[float, dict[str, float]]:
    """Validation MAE (radians) over modes Z2..ZJ, overall and per output path."""
    model.eval()
    j, n_paths = spec.n_modes, len(spec.outputs)
    sums = [0.0] * n_paths
    count = 0.0
    with torch.no_grad():
        for images, coeffs in data.val_batches(batch_size):
            x = normalise_input(images, spec, device)
            y = output_targets(torch.as_tensor(coeffs, device=device), spec).float()
            err = (model(x).float() - y).abs().reshape(-1, n_paths, j)[:, :, 1:]
            for p in range(n_paths):
                sums[p] += float(err[:, p].sum(dtype=torch.float64))
            count += err.shape[0] * (j - 1)
    totals = _all_sum([*sums, count], d, device)
    count = totals[-1]
    if count == 0:
        raise ValueError("the validation set is empty")
    by_path = {o: totals[p] / count for p, o in enumerate(spec.outputs)}
    return sum(totals[:-1]) / (count * n_paths), by_path
