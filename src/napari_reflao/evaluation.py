"""How well a network predicts aberrations on held-out data (the paper's error histograms).

For every held-out sample and every output path (excitation, detection) of a model:

- the **per-sample MAE**: mean over modes ``Z2..ZJ`` of ``|predicted - target|`` (radians;
  piston is left out, it is 0 in targets and predictions alike);
- the **random-pairing MAE**: the same error between the prediction and the target of another,
  randomly chosen sample (a random derangement), the paper's grey "random pairing" histogram --
  the error of a network that ignored its input but predicted plausible vectors;
- the **zero-prediction MAE**: ``mean |target|``, the error of predicting no aberration;
- the MAE **per mode** (``Z1..ZJ``; piston 0) and **per inversion parity** (even ``m``: modes
  doubled by a mirror; odd ``m``: modes cancelled; :func:`~napari_reflao.optics.zernike.parity`).

:func:`evaluate_predictions` works on arrays, :func:`evaluate_model` runs a model over batches;
:func:`napari_reflao.figures.histogram_figure` draws the histograms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics.zernike import parity_vector

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    import torch

    from napari_reflao.network import ModelSpec

__all__ = [
    "EvaluationReport",
    "PathEvaluation",
    "evaluate_model",
    "evaluate_predictions",
    "random_derangement",
]

PATHS = ("exc", "det")


@dataclass(frozen=True)
class PathEvaluation:
    """Errors of one output path (``"exc"`` or ``"det"``); all in radians.

    Attributes
    ----------
    path
        ``"exc"`` or ``"det"``.
    mae
        ``(n,)`` per-sample MAE over modes ``Z2..ZJ``.
    random_pairing_mae
        ``(n,)`` per-sample MAE of the prediction against another sample's target.
    zero_prediction_mae
        ``(n,)`` per-sample ``mean |target|`` over ``Z2..ZJ``.
    mae_per_mode
        ``(J,)`` MAE of each mode ``Z1..ZJ`` over the samples (``Z1``: 0).
    mae_even, mae_odd
        MAE over the even-``m`` / odd-``m`` modes (``Z2..ZJ``) and samples.
    """

    path: str
    mae: np.ndarray
    random_pairing_mae: np.ndarray
    zero_prediction_mae: np.ndarray
    mae_per_mode: np.ndarray
    mae_even: float
    mae_odd: float

    def summary(self) -> dict[str, Any]:
        """Plain-JSON summary: means, medians, per mode, per parity (radians; NaN -> None)."""
        return {
            "mae": _f(self.mae.mean()),
            "median_mae": _f(np.median(self.mae)),
            "random_pairing_mae": _f(self.random_pairing_mae.mean()),
            "zero_prediction_mae": _f(self.zero_prediction_mae.mean()),
            "mae_even": _f(self.mae_even),
            "mae_odd": _f(self.mae_odd),
            "mae_per_mode": [_f(v) for v in self.mae_per_mode],
        }


def _f(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class EvaluationReport:
    """Errors of a model on ``n_samples`` held-out samples (radians).

    Attributes
    ----------
    n_samples, n_modes
        Samples evaluated, modes per path ``J``.
    exc, det
        :class:`PathEvaluation` per output path; ``None`` where the model has no such output.
    data_kind, model_kind
        Dataset kind of the evaluated data and of the model's training data (may differ).
    info
        Free-form provenance (model path, data path...), plain JSON.
    """

    n_samples: int
    n_modes: int
    exc: PathEvaluation | None
    det: PathEvaluation | None
    data_kind: str | None = None
    model_kind: str | None = None
    info: dict[str, Any] | None = None

    def paths(self) -> list[PathEvaluation]:
        """The evaluated paths, in (exc, det) order."""
        return [p for p in (self.exc, self.det) if p is not None]

    def to_dict(self) -> dict[str, Any]:
        """One plain-JSON object; the headline keys are flat (``mae_exc``, ``mae_det``...)."""
        d: dict[str, Any] = {
            "n_samples": self.n_samples,
            "n_modes": self.n_modes,
            "units": "rad",
            "modes_averaged": f"Z2..Z{self.n_modes}",
            "data_kind": self.data_kind,
            "model_kind": self.model_kind,
        }
        for name in PATHS:
            p: PathEvaluation | None = getattr(self, name)
            s = p.summary() if p is not None else dict.fromkeys(
                ("mae", "median_mae", "random_pairing_mae", "zero_prediction_mae", "mae_even",
                 "mae_odd", "mae_per_mode")
            )
            for key, value in s.items():
                d[f"{key}_{name}"] = value
        d["info"] = dict(self.info or {})
        return d


def random_derangement(n: int, seed: int = 0) -> np.ndarray:
    """A seeded random permutation of ``range(n)`` with no fixed point (``n >= 2``).

    Parameters
    ----------
    n
        Length.
    seed
        Seed.

    Returns
    -------
    ndarray of int, shape (n,)
        ``perm[i] != i`` for all ``i``: a random cyclic order, each sample paired with its
        successor.
    """
    if n < 2:
        raise ValueError(f"a derangement needs at least 2 elements, got {n}")
    order = np.random.default_rng(seed).permutation(n)
    perm = np.empty(n, dtype=np.int64)
    perm[order] = np.roll(order, -1)
    return perm


def _path_eval(
    name: str, pred: np.ndarray, target: np.ndarray, perm: np.ndarray | None
) -> PathEvaluation:
    j = target.shape[1]
    err = np.abs(pred[:, 1:] - target[:, 1:]).astype(np.float64)
    par = parity_vector(j)[1:]
    if perm is not None:
        rnd = np.abs(pred[:, 1:] - target[perm, 1:]).mean(axis=1)
    else:
        rnd = np.full(target.shape[0], np.nan)
    per_mode = np.concatenate([[0.0], err.mean(axis=0)])
    even = err[:, par > 0].mean() if np.any(par > 0) else np.nan
    odd = err[:, par < 0].mean() if np.any(par < 0) else np.nan
    return PathEvaluation(
        path=name,
        mae=err.mean(axis=1),
        random_pairing_mae=rnd,
        zero_prediction_mae=np.abs(target[:, 1:]).mean(axis=1),
        mae_per_mode=per_mode,
        mae_even=float(even),
        mae_odd=float(odd),
    )


def evaluate_predictions(
    predicted: Mapping[str, np.ndarray | None],
    targets: np.ndarray,
    *,
    seed: int = 0,
    data_kind: str | None = None,
    model_kind: str | None = None,
    info: dict[str, Any] | None = None,
) -> EvaluationReport:
    """Errors of predictions against targets.

    Parameters
    ----------
    predicted
        ``{"exc": (n, J) or None, "det": (n, J) or None}`` (radians), as from
        :func:`~napari_reflao.network.predict`.
    targets
        ``(n, 2, J)`` true coefficients (rows exc, det; radians).
    seed
        Seed of the random pairing.
    data_kind, model_kind, info
        Stored in the report.

    Returns
    -------
    EvaluationReport
        With ``None`` for a path without prediction. With fewer than 2 samples the
        random-pairing MAE is NaN.
    """
    t = np.asarray(targets, dtype=np.float64)
    if t.ndim != 3 or t.shape[1] != 2 or t.shape[2] < 2:
        raise ValueError(f"targets must have shape (n, 2, J) with J >= 2, got {t.shape}")
    n, _, j = t.shape
    perm = random_derangement(n, seed) if n >= 2 else None
    out: dict[str, PathEvaluation | None] = {}
    for row, name in enumerate(PATHS):
        p = predicted.get(name)
        if p is None:
            out[name] = None
            continue
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (n, j):
            raise ValueError(f"predicted[{name!r}] has shape {p.shape}, expected {(n, j)}")
        out[name] = _path_eval(name, p, t[:, row], perm)
    if out["exc"] is None and out["det"] is None:
        raise ValueError("no predictions to evaluate (both exc and det are None)")
    return EvaluationReport(n, j, out["exc"], out["det"], data_kind, model_kind, info)


def evaluate_model(
    model: torch.nn.Module,
    spec: ModelSpec,
    batches: Iterable[tuple[Any, Any]],
    *,
    batch_size: int = 64,
    device: Any = None,
    seed: int = 0,
    data_kind: str | None = None,
    info: dict[str, Any] | None = None,
) -> EvaluationReport:
    """Run a model over held-out batches and evaluate its predictions.

    Parameters
    ----------
    model, spec
        From :func:`~napari_reflao.network.load_model`.
    batches
        Iterable of ``(uint8 (B, P, M, M), float32 (B, 2, J))`` (numpy or torch), e.g.
        ``iter_batches(store, 64, shuffle=False)`` or ``SimulatorSource.val_batches(64)``.
    batch_size
        Forward-pass batch size.
    device
        Where to run the model (default: where it is).
    seed
        Seed of the random pairing.
    data_kind, info
        Stored in the report.
    """
    from napari_reflao.network import predict

    preds: dict[str, list[np.ndarray]] = {name: [] for name in spec.outputs}
    targets = []
    for images, coeffs in batches:
        c = np.asarray(coeffs.cpu() if hasattr(coeffs, "cpu") else coeffs, dtype=np.float32)
        if c.ndim != 3 or c.shape[1:] != (2, spec.n_modes):
            raise ValueError(
                f"data coefficients have shape {c.shape[1:]} per sample but the model predicts "
                f"(2, {spec.n_modes}): the data must have J = {spec.n_modes} modes"
            )
        out = predict(model, spec, images, batch_size=batch_size, device=device)
        for name in spec.outputs:
            preds[name].append(out[name])  # type: ignore[arg-type]
        targets.append(c)
    if not targets:
        raise ValueError("no samples to evaluate")
    joined: dict[str, np.ndarray | None] = dict.fromkeys(PATHS)
    for name in spec.outputs:
        joined[name] = np.concatenate(preds[name])
    return evaluate_predictions(
        joined, np.concatenate(targets), seed=seed, data_kind=data_kind, model_kind=spec.kind,
        info=info,
    )
