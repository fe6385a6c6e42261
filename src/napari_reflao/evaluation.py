"""How well a network predicts aberrations on held-out data (the paper's error histograms).

For every held-out sample and every output path (excitation, detection) of a model:

- the **per-sample MAE**: mean over modes ``Z2..ZJ`` of ``|predicted - target|`` (radians;
  piston is left out, it is 0 in targets and predictions alike);
- the **random-pairing MAE**: the same error between the prediction and the target of another,
  randomly chosen sample (a random derangement), the paper's grey "random pairing" histogram --
  the error of a network that ignored its input but predicted plausible vectors;
- the **zero-prediction MAE**: ``mean |target|``, the error of predicting no aberration;
- the MAE **per mode** (``Z1..ZJ``; piston 0) and **per inversion parity** (even ``m``: modes
  doubled by a mirror; odd ``m``: modes cancelled; :func:`~napari_reflao.optics.zernike.parity`);
- the same three MAEs **stratified** by the strength of the target (its RMS wavefront
  ``sqrt(sum_{j>=2} c_j^2)``, radians, in the bins :data:`RMS_BINS_RAD`) and, where the
  samples' spectra are known (:func:`~napari_reflao.datasets.draw_spectra`), by spectrum. Within
  a stratum the random pairing pairs samples of that stratum only (a seeded derangement of its
  members): the chance level of a network that predicts plausible vectors *of that strength*.

:func:`evaluate_predictions` works on arrays, :func:`evaluate_model` runs a model over batches;
:func:`napari_reflao.figures.histogram_figure` draws the histograms.
"""

from __future__ import annotations

import itertools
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
    "RMS_BINS_RAD",
    "EvaluationReport",
    "PathEvaluation",
    "evaluate_model",
    "evaluate_predictions",
    "random_derangement",
]

PATHS = ("exc", "det")

RMS_BINS_RAD: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0, 1.5, 2.2, 3.0)
"""Edges (radians RMS) of the strength strata; a last open bin holds targets above 3 rad."""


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
    target_rms
        ``(n,)`` RMS wavefront of each target, radians (``sqrt(sum_{j>=2} c_j^2)``).
    strata
        ``{"rms": [stratum, ...], "spectrum": {name: stratum}}``, each stratum a dict of
        ``low_rad``/``high_rad`` (strength bins only; ``None`` for an open end), ``n``, ``mae``,
        ``median_mae``, ``random_pairing_mae`` (within the stratum; ``None`` below 2 samples)
        and ``zero_prediction_mae`` (radians). ``"spectrum"`` is empty when the spectra are
        unknown. Empty bins are left out.
    """

    path: str
    mae: np.ndarray
    random_pairing_mae: np.ndarray
    zero_prediction_mae: np.ndarray
    mae_per_mode: np.ndarray
    mae_even: float
    mae_odd: float
    target_rms: np.ndarray | None = None
    strata: dict[str, Any] | None = None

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

    def strata_keys(self) -> dict[str, Any]:
        """Flat per-stratum keys: ``mae_det_rms_0.25-0.5``, ``n_det_spectrum_smooth``...

        For every stratum ``S`` of :attr:`strata` and ``Q`` in ``n``, ``mae``, ``median_mae``,
        ``random_pairing_mae``, ``zero_prediction_mae``: ``Q_<path>_rms_<low>-<high>`` (the
        open last bin ``<low>-inf``) and ``Q_<path>_spectrum_<name>`` (radians but ``n``).
        """
        out: dict[str, Any] = {}
        strata = self.strata or {}
        items = [(f"rms_{_edge(st['low_rad'])}-{_edge(st['high_rad'])}", st)
                 for st in strata.get("rms", [])]
        items += [(f"spectrum_{name}", st) for name, st in strata.get("spectrum", {}).items()]
        for tag, st in items:
            for q in ("n", "mae", "median_mae", "random_pairing_mae", "zero_prediction_mae"):
                out[f"{q}_{self.path}_{tag}"] = st[q]
        return out


def _edge(v: float | None) -> str:
    return "inf" if v is None else f"{v:g}"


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
    rms_bins_rad: tuple[float, ...] = RMS_BINS_RAD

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
        d["rms_bins_rad"] = list(self.rms_bins_rad)
        for name in PATHS:
            p = getattr(self, name)
            d[f"strata_{name}"] = p.strata if p is not None else None
            if p is not None:
                d.update(p.strata_keys())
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


def _stratum(
    err: np.ndarray, pred: np.ndarray, target: np.ndarray, members: np.ndarray, seed: int
) -> dict[str, Any]:
    """Summary of the samples ``members`` (indices); random pairing within them."""
    rnd: float | None = None
    if members.size >= 2:
        perm = members[random_derangement(members.size, seed)]
        rnd = _f(np.abs(pred[members, 1:] - target[perm, 1:]).mean())
    e = err[members].mean(axis=1)
    return {
        "n": int(members.size), "mae": _f(e.mean()), "median_mae": _f(np.median(e)),
        "random_pairing_mae": rnd,
        "zero_prediction_mae": _f(np.abs(target[members, 1:]).mean()),
    }


def _strata(
    err: np.ndarray, pred: np.ndarray, target: np.ndarray, rms: np.ndarray,
    spectra: np.ndarray | None, bins: tuple[float, ...], seed: int,
) -> dict[str, Any]:
    edges = [*bins, None]
    by_rms = []
    for k in range(len(bins)):
        lo, hi = edges[k], edges[k + 1]
        assert lo is not None  # edges[k] is bins[k] for k < len(bins)
        inside = rms >= lo if hi is None else (rms >= lo) & (rms < hi)
        members = np.flatnonzero(inside)
        if members.size:
            by_rms.append({"low_rad": float(lo), "high_rad": None if hi is None else float(hi),
                           **_stratum(err, pred, target, members, seed + k)})
    by_spectrum: dict[str, Any] = {}
    if spectra is not None:
        for k, name in enumerate(sorted({str(x) for x in spectra} - {""})):
            members = np.flatnonzero(spectra == name)
            by_spectrum[name] = _stratum(err, pred, target, members, seed + 1000 + k)
    return {"rms": by_rms, "spectrum": by_spectrum}


def _path_eval(
    name: str, pred: np.ndarray, target: np.ndarray, perm: np.ndarray | None,
    spectra: np.ndarray | None = None, bins: tuple[float, ...] = RMS_BINS_RAD, seed: int = 0,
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
    rms = np.sqrt(np.sum(target[:, 1:] ** 2, axis=1))
    return PathEvaluation(
        path=name,
        mae=err.mean(axis=1),
        random_pairing_mae=rnd,
        zero_prediction_mae=np.abs(target[:, 1:]).mean(axis=1),
        mae_per_mode=per_mode,
        mae_even=float(even),
        mae_odd=float(odd),
        target_rms=rms,
        strata=_strata(err, pred, target, rms, spectra, bins, seed),
    )


def evaluate_predictions(
    predicted: Mapping[str, np.ndarray | None],
    targets: np.ndarray,
    *,
    seed: int = 0,
    data_kind: str | None = None,
    model_kind: str | None = None,
    info: dict[str, Any] | None = None,
    spectra: np.ndarray | None = None,
    rms_bins_rad: tuple[float, ...] = RMS_BINS_RAD,
) -> EvaluationReport:
    """Errors of predictions against targets, overall and stratified by strength and spectrum.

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
    spectra
        ``(n, 2)`` spectrum name of each target (columns exc, det), as
        :func:`~napari_reflao.datasets.draw_spectra` gives; ``None``: unknown (no spectrum
        strata).
    rms_bins_rad
        Increasing edges of the strength strata, radians RMS, starting at 0; targets at or
        above the last edge form an open last bin.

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
    bins = tuple(float(b) for b in rms_bins_rad)
    if not bins or bins[0] != 0.0 or any(b >= c for b, c in itertools.pairwise(bins)):
        raise ValueError(f"rms_bins_rad must increase from 0, got {list(rms_bins_rad)}")
    sp = None
    if spectra is not None:
        sp = np.asarray(spectra).astype(str)
        if sp.shape != (n, 2):
            raise ValueError(f"spectra must have shape {(n, 2)} (exc, det), got {sp.shape}")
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
        out[name] = _path_eval(name, p, t[:, row], perm, None if sp is None else sp[:, row],
                               bins, seed)
    if out["exc"] is None and out["det"] is None:
        raise ValueError("no predictions to evaluate (both exc and det are None)")
    return EvaluationReport(n, j, out["exc"], out["det"], data_kind, model_kind, info, bins)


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
    spectra: np.ndarray | None = None,
    rms_bins_rad: tuple[float, ...] = RMS_BINS_RAD,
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
    spectra, rms_bins_rad
        As in :func:`evaluate_predictions` (``spectra`` in the order of the batches).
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
        info=info, spectra=spectra, rms_bins_rad=rms_bins_rad,
    )
