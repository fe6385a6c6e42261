"""Inference: uint8 focus stacks in, Zernike coefficients (radians) out.

Input: ``(B, P, M, M)`` uint8 stacks (``P = 3`` planes, ``M = 192`` pixels on the rig), divided
by 255. Output: ``len(outputs) * J`` values, the concatenation ``(exc Z1..ZJ, det Z1..ZJ)`` (or
``det Z1..ZJ``) in radians. The piston columns are part of the output, as in the paper, but
carry no information; :func:`predict` sets them to 0.

A network with a variance head attached (:func:`~napari_reflao.network.attach_uncertainty`;
:func:`~napari_reflao.network.load_model` attaches the one saved beside a model) also gives a
per-mode standard deviation of each prediction (``"exc_sigma"``, ``"det_sigma"``, radians).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from napari_reflao.network._architectures import (
    _unwrap,
    penultimate_features,
    uncertainty_head,
)

if TYPE_CHECKING:
    from torch import nn

    from napari_reflao.network.spec import ModelSpec

__all__ = ["normalise_input", "predict", "split_outputs"]


def normalise_input(
    stacks: np.ndarray | torch.Tensor, spec: ModelSpec, device: Any = None
) -> torch.Tensor:
    """uint8 stacks ``(B, P, M, M)`` -> float32 network input on ``device``.

    Parameters
    ----------
    stacks
        8-bit camera stacks (numpy or torch), shape ``(B,) + spec.input_shape``.
    spec
        The model's metadata (input shape and normalisation).
    device
        torch device of the result.
    """
    t = torch.as_tensor(stacks)
    if t.dtype != torch.uint8:
        raise ValueError(
            f"stacks must be uint8 camera images (the network was trained on 8-bit images), "
            f"got dtype {t.dtype}"
        )
    if t.ndim != 4 or tuple(t.shape[1:]) != spec.input_shape:
        raise ValueError(
            f"stacks must have shape (B, {', '.join(map(str, spec.input_shape))}), "
            f"got {tuple(t.shape)}"
        )
    t = t.to(device) if device is not None else t
    return t.to(torch.float32).mul_(1.0 / 255.0)


def split_outputs(y: np.ndarray, spec: ModelSpec) -> dict[str, np.ndarray | None]:
    """Raw outputs ``(B, len(outputs) * J)`` -> ``{"exc", "det"}`` arrays, piston 0 (radians)."""
    j = spec.n_modes
    out: dict[str, np.ndarray | None] = {"exc": None, "det": None}
    for i, name in enumerate(spec.outputs):
        part = np.array(y[:, i * j : (i + 1) * j], dtype=np.float32)
        part[:, 0] = 0.0
        out[name] = part
    return out


def predict(
    model: nn.Module,
    spec: ModelSpec,
    stacks: np.ndarray | torch.Tensor,
    *,
    batch_size: int = 64,
    device: Any = None,
    uncertainty: bool = True,
) -> dict[str, np.ndarray | None]:
    """Excitation and detection aberrations predicted from focus stacks (radians).

    Parameters
    ----------
    model, spec
        As returned by :func:`load_model` (the module is switched to evaluation mode).
    stacks
        uint8 stacks ``(B, P, M, M)`` or a single ``(P, M, M)`` stack.
    batch_size
        Stacks per forward pass.
    device
        Where to run (default: the module's device).
    uncertainty
        Also run the model's variance head, when it has one (default).

    Returns
    -------
    dict
        ``{"exc": (B, J) or None, "det": (B, J) or None}`` float32 Zernike coefficients
        ``Z1..ZJ`` in radians, piston column 0; ``None`` for a path the model does not output.
        A single stack gives ``(1, J)`` arrays. Also ``"exc_sigma"`` / ``"det_sigma"``: the
        calibrated standard deviation of each coefficient (radians, piston 0), ``None`` for a
        path the model does not output or a model without a variance head. The predictions
        are the same with or without a head.

    Raises
    ------
    ValueError
        Stacks of another shape or dtype; a variance head that gives a sigma that is not finite
        and > 0 (a broken head: refused rather than passed on to the uncertainty gate).
    """
    model = _unwrap(model)
    if device is None:
        try:
            device = next(model.parameters()).device
        except StopIteration:  # pragma: no cover - every architecture has parameters
            device = torch.device("cpu")
    t = torch.as_tensor(stacks)
    if t.ndim == 3:
        t = t[None]
    if not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    model.eval()
    head = uncertainty_head(model) if uncertainty else None
    if head is not None:
        head.to(device).eval()
    chunks, sigmas = [], []
    with torch.inference_mode():
        for s in range(0, t.shape[0], batch_size):
            x = normalise_input(t[s : s + batch_size], spec, device)
            if head is None:
                chunks.append(model(x).float().cpu().numpy())
                continue
            features, y = penultimate_features(model, x)
            chunks.append(y.float().cpu().numpy())
            sigmas.append(head.sigma(head(features, y)).float().cpu().numpy())
    outputs = np.concatenate(chunks) if chunks else np.zeros((0, spec.n_outputs), np.float32)
    out = split_outputs(outputs, spec)
    out["exc_sigma"] = out["det_sigma"] = None
    if head is not None:
        sig = np.concatenate(sigmas) if sigmas else np.zeros((0, spec.n_outputs), np.float32)
        bad = ~(np.isfinite(sig) & (sig > 0))
        if bad.any():  # a broken head (a zero feature std, a temperature <= 0): say so here
            raise ValueError(
                f"the model's variance head gave {int(bad.sum())} of {bad.size} sigmas that are "
                "not finite and > 0 (NaN, inf or <= 0): the head is broken (a zero feature_std "
                "or sigma_scale?); retrain it with `reflao train-uncertainty`, or remove it "
                "(uncertainty.json and uncertainty.safetensors)"
            )
        parts = split_outputs(sig, spec)  # piston: 0, as its prediction
        out["exc_sigma"], out["det_sigma"] = parts["exc"], parts["det"]
    return out
