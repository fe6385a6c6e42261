"""A variance head for a trained network: per-mode uncertainty, fitted post hoc and calibrated.

The mean network is **frozen**: the head learns the size of *its* errors, so attaching one
cannot change a prediction or cost accuracy, and it can be attached to any trained model.

1. **Residuals.** Fresh simulated samples (the optics recorded in the model; seeds the mean
   network never saw) are rendered and passed once through the frozen network, keeping its
   penultimate features ``f`` (:func:`~napari_reflao.network.penultimate_features`), its
   prediction ``mu`` and the truth ``y``. By default the aberration strength is drawn
   log-uniformly over ``rms_range_rad`` (per-sample RMS over Z2..ZJ): the strengths a user
   meets (a closed loop's small residuals included), not only the one the model was trained
   at -- the head must say where the mean network is lost. Samples are cached in chunks under
   ``OUT/cache/``, so an interrupted run resumes where it stopped.
2. **Head.** :class:`~napari_reflao.network.UncertaintyHead` maps ``(f, mu)`` to
   ``log sigma^2`` per output, trained with the Gaussian negative log-likelihood
   ``(log sigma^2 + (y - mu)^2 / sigma^2) / 2`` (modes Z2..ZJ) on a training split, the best
   state on a calibration split kept.
3. **Calibration.** A temperature ``s_j`` per output (``sigma = s_j * exp(log_var / 2)``)
   fitted on the calibration split so that 68.27 % of its errors in that mode fall within
   ``+/- sigma`` (the NLL fits variances; a heavy-tailed error then covers more than 68 % at
   one sigma, and one temperature for all modes leaves the even and odd modes of a mirror
   network off in opposite directions).
4. **Report** on a third, held-out split: the coverage of ``+/- sigma`` (target 68.27 %) and
   ``+/- 2 sigma`` (95.45 %), overall, per strength bin, per mode and per parity, the NLL
   against a constant sigma per mode, and a reliability figure
   (:func:`uncertainty_figure`).
"""

from __future__ import annotations

import io
import itertools
import json
import math
import shutil
import time
import warnings
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from napari_reflao._util import atomic_write_bytes, atomic_write_text, check_int, read_json

if TYPE_CHECKING:
    import os
    from collections.abc import Callable

    import torch
    from torch import nn

    from napari_reflao.network import ModelSpec, UncertaintyHead

__all__ = [
    "COVERAGE_1SIGMA",
    "STRENGTH_BINS_RAD",
    "UncertaintyConfig",
    "coverage_report",
    "fit_scale",
    "train_uncertainty",
    "uncertainty_figure",
]

COVERAGE_1SIGMA = math.erf(1 / math.sqrt(2))  # 0.6827: a Gaussian within +/- one sigma
COVERAGE_2SIGMA = math.erf(2 / math.sqrt(2))  # 0.9545
STRENGTH_BINS_RAD = (0.0, 0.1, 0.25, 0.5, 1.0, 1.5, 2.5, 3.5)
"""Edges of the strength bins of the report (RMS over Z2..ZJ of the true aberration, rad)."""


@dataclass(frozen=True)
class UncertaintyConfig:
    """How a variance head is trained and calibrated.

    Attributes
    ----------
    n_train, n_calib, n_test
        Samples of the training, calibration and held-out report splits.
    rms_range_rad
        Per-sample strength (RMS over Z2..ZJ of the predicted path's aberration, radians)
        drawn log-uniformly over this range, the recipe's spectrum kept; ``None``: the
        distribution recorded in the model (its own training data's).
    steps, batch_size, lr, weight_decay
        Optimisation of the head (AdamW, cosine decay).
    hidden
        Width of the head's hidden layers.
    seed
        Seed of the samples (the training split; calibration and test use ``seed + 1`` and
        ``seed + 2``: keep them apart from the mean network's training seeds) and of the head.
    chunk
        Samples rendered and cached at a time.
    """

    n_train: int = 12288
    n_calib: int = 2048
    n_test: int = 2048
    rms_range_rad: tuple[float, float] | None = (0.05, 2.2)
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 128
    seed: int = 7001
    chunk: int = 512

    def __post_init__(self) -> None:
        for name in ("n_train", "n_calib", "n_test", "steps", "batch_size", "hidden", "chunk"):
            check_int(getattr(self, name), name, 1)
        check_int(self.seed, "seed", 0)
        if self.rms_range_rad is not None:
            lo, hi = (float(v) for v in self.rms_range_rad)
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"rms_range_rad must be 0 < lo <= hi, got {self.rms_range_rad}")
            object.__setattr__(self, "rms_range_rad", (lo, hi))
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ValueError("lr must be > 0 and weight_decay >= 0")


# ------------------------------------------------------------------------------ samples
def _output_columns(spec: ModelSpec) -> list[int]:
    """Row of the (2, J) coefficient array (0 exc, 1 det) for each output path, in order."""
    return [("exc", "det").index(name) for name in spec.outputs]


def strength_rad(coeffs: np.ndarray, spec: ModelSpec) -> np.ndarray:
    """Per-sample strength: RMS over Z2..ZJ of the first output path's true aberration."""
    row = _output_columns(spec)[0]
    c = np.asarray(coeffs)[:, row, 1:]
    return cast("np.ndarray", np.sqrt(np.sum(c.astype(float) ** 2, axis=1)))


class _Renderer:
    """Samples of a model's optics at a chosen strength distribution (pure function of index)."""

    def __init__(self, spec: ModelSpec, cfg: UncertaintyConfig, seed: int) -> None:
        import torch

        from napari_reflao.optics import ForwardModel
        from napari_reflao.training._simulator_source import SimulatorSource

        if not spec.optical_params.get("optics"):
            raise ValueError("the model records no optics to simulate its residuals with")
        self.spec, self.cfg, self.seed = spec, cfg, seed
        self.sim = SimulatorSource.from_optical_params(
            spec.optical_params, spec.kind, spec.n_modes, seed=seed, val_size=1
        )
        self.sim.setup(torch.device("cpu"), 0, 1)
        self.model = ForwardModel(
            self.sim.params, self.sim.imperfections, spec.n_modes, backend="torch"
        )

    def render(self, start: int, count: int) -> tuple[Any, np.ndarray]:
        """uint8 stacks ``(n, P, M, M)`` (torch) and coefficients ``(n, 2, J)`` (numpy)."""
        from napari_reflao.datasets import draw_modulations

        sim = self.sim
        drawn = getattr(sim, "draw", None)  # the model's recorded strength/spectrum draw
        extra = () if drawn is None else (drawn,)
        c = draw_modulations(sim.kind, self.seed, start, count, sim.n_modes, sim.scale,
                             sim.coupling, *extra)
        if self.cfg.rms_range_rad is None:  # the model's own distribution
            return self._stacks(c, start), c.astype(np.float32)
        lo, hi = self.cfg.rms_range_rad
        target = np.array([
            math.exp(np.random.default_rng([self.seed, 71, start + k]).uniform(
                math.log(lo), math.log(hi)))
            for k in range(count)
        ])
        now = strength_rad(c, self.spec)
        c = c * (target / np.maximum(now, 1e-12))[:, None, None]
        return self._stacks(c, start), c.astype(np.float32)

    def _stacks(self, c: np.ndarray, start: int) -> Any:
        """Stacks of ``c`` (changed in place where a sample is too strong for the grid).

        A sample whose phase steps exceed pi between pupil pixels (a coupled detection path
        30 % stronger than the excitation at the top of the range) is scaled down by 0.8
        until the grid samples it; the truth recorded is what was rendered.
        """
        import torch

        from napari_reflao.optics import PhaseStepError

        sim = self.sim
        try:
            return self.model.stacks(c[:, 0], c[:, 1], sim.sample, sim.camera,
                                     rng=[self.seed, start])
        except PhaseStepError:
            pass
        out = []
        for k in range(len(c)):
            for _ in range(20):
                try:
                    out.append(self.model.stacks(c[k : k + 1, 0], c[k : k + 1, 1], sim.sample,
                                                 sim.camera, rng=[self.seed, start + k]))
                    break
                except PhaseStepError:
                    c[k] *= 0.8
        return torch.cat(out)


def _features(model: nn.Module, spec: ModelSpec, images: Any) -> tuple[np.ndarray, np.ndarray]:
    import torch

    from napari_reflao.network import normalise_input, penultimate_features

    with torch.inference_mode():
        f, y = penultimate_features(model, normalise_input(images, spec))
    return f.float().numpy(), y.float().numpy()


_CHUNK_KEYS = ("features", "outputs", "coeffs")


def _read_chunk(path: Path, count: int, spec: ModelSpec, width: int | None) -> dict[str, Any]:
    """A cached chunk of ``count`` samples; ``ValueError`` for anything but what was written.

    A file cut short (a copy, a disk error), of other shapes (another run's chunk) or holding
    NaN is not this run's: the caller makes it again. Never unpickles.
    """
    try:
        with path.open("rb") as fh, np.load(fh, allow_pickle=False) as z:
            if sorted(z.files) != sorted(_CHUNK_KEYS):
                raise ValueError(f"holds {sorted(z.files)}, not {list(_CHUNK_KEYS)}")
            part = {k: z[k] for k in _CHUNK_KEYS}
    except (OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise ValueError(f"cut short or damaged: {type(exc).__name__}: {exc}") from None
    want = {"features": (count, width if width is not None else part["features"].shape[-1]),
            "outputs": (count, spec.n_outputs), "coeffs": (count, 2, spec.n_modes)}
    for k, shape in want.items():
        a = part[k]
        if a.shape != shape or a.dtype.kind != "f":
            raise ValueError(f"{k} is {a.dtype} {a.shape}, expected float {shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{k} holds NaN or inf")
    return part


def _write_chunk(path: Path, part: dict[str, np.ndarray]) -> None:
    """Write a chunk atomically (never a torn file), with the permissions the umask gives."""
    buf = io.BytesIO()
    np.savez(buf, **part)  # type: ignore[arg-type]  # stub: **kwds vs allow_pickle: bool
    atomic_write_bytes(Path(path), buf.getvalue())


def _collect(
    model: nn.Module,
    spec: ModelSpec,
    cfg: UncertaintyConfig,
    split: str,
    seed: int,
    n: int,
    cache: Path,
    progress: Callable[[str, int, int], None] | None,
    notice: Callable[[str], None],
) -> dict[str, np.ndarray]:
    """Features, predictions, truth of ``n`` samples of ``split``, cached in chunks.

    A cached chunk that cannot be read back as written (:func:`_read_chunk`) is made again,
    and ``notice`` says so in one line.
    """
    from napari_reflao.network._files import _feature_width

    width = _feature_width(spec)
    renderer: _Renderer | None = None
    parts: list[dict[str, np.ndarray]] = []
    for start in range(0, n, cfg.chunk):
        count = min(cfg.chunk, n - start)
        path = cache / f"{split}-{start:07d}-{count}.npz"
        part = None
        if path.is_file():
            try:
                part = _read_chunk(path, count, spec, width)
            except ValueError as exc:
                notice(f"the cached samples {path} cannot be used ({exc}): making them "
                       "again")
        if part is None:
            if renderer is None:
                renderer = _Renderer(spec, cfg, seed)
            images, coeffs = renderer.render(start, count)
            f, y = _features(model, spec, images)
            part = {"features": f.astype(np.float16), "outputs": y, "coeffs": coeffs}
            _write_chunk(path, part)
        parts.append(part)
        if progress is not None:
            progress(split, start + count, n)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _residuals(data: dict[str, np.ndarray], spec: ModelSpec) -> np.ndarray:
    """``truth - prediction`` ``(n, len(outputs) * J)`` in the network's output order."""
    truth = np.concatenate([data["coeffs"][:, r] for r in _output_columns(spec)], axis=1)
    return cast("np.ndarray", (truth - data["outputs"]).astype(np.float32))


def _mode_mask(spec: ModelSpec) -> np.ndarray:
    """``True`` for the Z2..ZJ columns of every output path (piston carries nothing)."""
    m = np.ones((len(spec.outputs), spec.n_modes), dtype=bool)
    m[:, 0] = False
    return m.ravel()


# ------------------------------------------------------------------------------ the head
def _fit_head(
    train: dict[str, np.ndarray],
    calib: dict[str, np.ndarray],
    spec: ModelSpec,
    cfg: UncertaintyConfig,
    progress: Callable[[str, int, int], None] | None,
) -> tuple[UncertaintyHead, list[dict[str, float]]]:
    import torch

    from napari_reflao.network import UncertaintyHead

    torch.manual_seed(cfg.seed)
    mask = torch.as_tensor(_mode_mask(spec))
    f_tr = torch.as_tensor(train["features"]).float()
    y_tr = torch.as_tensor(train["outputs"])
    r_tr = torch.as_tensor(_residuals(train, spec))
    f_ca = torch.as_tensor(calib["features"]).float()
    y_ca = torch.as_tensor(calib["outputs"])
    r_ca = torch.as_tensor(_residuals(calib, spec))
    head = UncertaintyHead(f_tr.shape[1], spec.n_outputs, hidden=cfg.hidden)
    with torch.no_grad():
        head.feature_mean.copy_(f_tr.mean(0))
        head.feature_std.copy_(f_tr.std(0).clamp_min(1e-3))
        last = cast("nn.Linear", head.net[-1])
        last.weight.mul_(0.01)
        last.bias.copy_(torch.log((r_tr**2).mean(0).clamp_min(1e-8)))

    def nll(h: UncertaintyHead, f: torch.Tensor, y: torch.Tensor, r: torch.Tensor) -> Any:
        lv = h(f, y)[:, mask]
        return 0.5 * (lv + r[:, mask] ** 2 * torch.exp(-lv)).mean()

    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    best, best_state, history = math.inf, None, []
    n = f_tr.shape[0]
    every = max(1, min(200, cfg.steps // 10))
    for step in range(1, cfg.steps + 1):
        head.train()
        idx = torch.randint(0, n, (min(cfg.batch_size, n),), generator=gen)
        loss = nll(head, f_tr[idx], y_tr[idx], r_tr[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % every == 0 or step == cfg.steps:
            head.eval()
            with torch.no_grad():
                val = float(nll(head, f_ca, y_ca, r_ca))
            history.append({"step": step, "train_nll": float(loss.detach()), "calib_nll": val})
            if val < best:
                best = val
                best_state = {k: v.clone() for k, v in head.state_dict().items()}
            if progress is not None:
                progress("head", step, cfg.steps)
    assert best_state is not None
    head.load_state_dict(best_state)
    head.eval()
    return head, history


def _raw_sigma(head: UncertaintyHead, data: dict[str, np.ndarray]) -> np.ndarray:
    """The head's sigma before its calibration scale (radians), ``(n, n_outputs)``."""
    import torch

    with torch.no_grad():
        lv = head(torch.as_tensor(data["features"]).float(), torch.as_tensor(data["outputs"]))
        return torch.exp(0.5 * lv).numpy()


def fit_scale(abs_error: np.ndarray, sigma: np.ndarray, coverage: float = COVERAGE_1SIGMA) -> float:
    """The temperature ``s`` for which ``|error| <= s * sigma`` holds for ``coverage`` of entries.

    The ``coverage`` quantile of ``|error| / sigma``: exact on the data it is fitted to.
    """
    z = np.abs(np.asarray(abs_error, dtype=float)) / np.asarray(sigma, dtype=float)
    z = z[np.isfinite(z)]
    if z.size == 0:
        raise ValueError("no finite error/sigma pairs to fit the scale to")
    return float(np.quantile(z, coverage))


def coverage_report(
    error: np.ndarray,
    sigma: np.ndarray,
    strength: np.ndarray,
    spec: ModelSpec,
    *,
    bins: tuple[float, ...] = STRENGTH_BINS_RAD,
) -> dict[str, Any]:
    """Coverage of the ``+/- sigma`` and ``+/- 2 sigma`` intervals (fractions), and more.

    Parameters
    ----------
    error, sigma
        ``(n, len(outputs) * J)`` prediction errors and calibrated sigmas (radians).
    strength
        ``(n,)`` RMS of each sample's true aberration (radians), for the strength bins.
    spec
        The network's metadata (outputs, J).
    bins
        Strength bin edges (radians); samples outside them only count overall.

    Returns
    -------
    dict
        ``coverage_1sigma`` / ``coverage_2sigma`` overall (targets 0.6827 / 0.9545),
        ``nll`` against ``nll_constant_sigma`` (one sigma per mode, the RMS error: what a head
        that knows nothing of the sample scores), ``rms_error_rad`` and ``rms_sigma_rad``;
        ``per_bin`` (strength bins), ``per_mode`` (per path, Noll order, piston ``None``) and
        ``per_parity`` (even / odd m) coverages.
    """
    from napari_reflao.optics.zernike import parity_vector

    mask = _mode_mask(spec)
    e = np.abs(np.asarray(error, dtype=float))
    s = np.asarray(sigma, dtype=float)

    def cov(sel_rows: Any = slice(None), sel_cols: Any = mask) -> dict[str, float | int]:
        ee, ss = e[sel_rows][:, sel_cols], s[sel_rows][:, sel_cols]
        if ee.size == 0:
            return {"n": 0}
        return {
            "n": int(ee.shape[0]),
            "coverage_1sigma": float(np.mean(ee <= ss)),
            "coverage_2sigma": float(np.mean(ee <= 2 * ss)),
            "rms_error_rad": float(np.sqrt(np.mean(ee**2))),
            "rms_sigma_rad": float(np.sqrt(np.mean(ss**2))),
        }

    em, sm = e[:, mask], s[:, mask]
    const = np.sqrt(np.mean(em**2, axis=0))
    gauss = 0.5 * math.log(2 * math.pi)
    report: dict[str, Any] = {
        **cov(),
        "target_1sigma": COVERAGE_1SIGMA,
        "target_2sigma": COVERAGE_2SIGMA,
        "nll": float(np.mean(np.log(sm) + 0.5 * (em / sm) ** 2) + gauss),
        "nll_constant_sigma": float(np.mean(np.log(const) + 0.5 * (em / const) ** 2) + gauss),
        "per_bin": [],
    }
    st = np.asarray(strength, dtype=float)
    for lo, hi in itertools.pairwise(bins):
        rows = (st >= lo) & (st < hi)
        report["per_bin"].append({"rms_lo_rad": lo, "rms_hi_rad": hi, **cov(rows)})
    j = spec.n_modes
    par = parity_vector(j)
    report["per_mode"] = {}
    report["per_parity"] = {}
    for i, name in enumerate(spec.outputs):
        cols = slice(i * j, (i + 1) * j)
        report["per_mode"][name] = [
            None if k == 0 else float(np.mean(e[:, i * j + k] <= s[:, i * j + k]))
            for k in range(j)
        ]
        for p, label in ((1, "even"), (-1, "odd")):
            sel = np.zeros(e.shape[1], dtype=bool)
            sel[cols] = par == p
            sel &= mask
            report["per_parity"][f"{label}_{name}"] = cov(sel_cols=sel)
    return report


# ------------------------------------------------------------------------------ the run
def _warn(line: str) -> None:
    warnings.warn(line, UserWarning, stacklevel=3)


@dataclass
class UncertaintyResult:
    """Outcome of :func:`train_uncertainty`."""

    head: Any
    meta: dict[str, Any]
    report: dict[str, Any]
    out: Path
    history: list[dict[str, float]] = field(default_factory=list)


def train_uncertainty(
    model_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: UncertaintyConfig | None = None,
    *,
    attach: bool = False,
    keep_cache: bool = False,
    figure: str | os.PathLike[str] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    notice: Callable[[str], None] | None = None,
) -> UncertaintyResult:
    """Train, calibrate and measure a variance head for a trained model.

    Parameters
    ----------
    model_path
        Model directory or shipped name (``network2``, ``network3``); the mean network is
        loaded frozen (a head already beside it is ignored).
    out
        Work directory: ``cache/`` (resumable sample chunks), the head
        (``uncertainty.safetensors`` + ``uncertainty.json``) and ``uncertainty-report.json``.
        A run again with the same directory and configuration reuses the cached chunks.
    config
        :class:`UncertaintyConfig` (defaults: 12 288 + 2 048 + 2 048 samples, 3 000 steps).
    attach
        Also write the head into the model directory (so :func:`load_model` attaches it).
    keep_cache
        Keep ``OUT/cache/`` after a successful run (default: delete it; about 0.1 GB).
    figure
        Write the reliability figure there (PNG).
    progress
        ``progress(stage, done, total)`` with stage ``"train"``, ``"calib"``, ``"test"``
        (samples) or ``"head"`` (steps).
    notice
        ``notice(line)`` for what the run does of its own accord (a damaged cache chunk made
        again); default: a ``UserWarning``.

    Every file is written atomically with the permissions the umask gives; a cached chunk or
    ``cache/identity.json`` that cannot be read back (cut short, another run's) is made again.
    """
    import torch

    from napari_reflao import __version__
    from napari_reflao.network import (
        attach_uncertainty,
        load_model,
        resolve_model_path,
        save_uncertainty,
    )
    from napari_reflao.network._files import METADATA_FILE

    cfg = config if config is not None else UncertaintyConfig()
    t0 = time.perf_counter()
    path = resolve_model_path(model_path)
    model, spec = load_model(path)
    attach_uncertainty(model, None)  # frozen mean network only
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    say = notice if notice is not None else _warn
    model_sha = read_json(path / METADATA_FILE, what="model metadata")["weights_sha256"]
    out = Path(out)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    samples = ("n_train", "n_calib", "n_test", "rms_range_rad", "seed", "chunk")
    identity = {"model_weights_sha256": model_sha,
                "samples": {k: getattr(cfg, k) for k in samples}}
    ident_path = cache / "identity.json"
    if ident_path.is_file():
        try:
            recorded = read_json(ident_path, what="cache identity", max_bytes=1 << 20)
        except ValueError as exc:  # cut short or garbled: its chunks cannot be vouched for
            say(f"{exc}: making the cache again")
            for chunk in cache.glob("*.npz"):
                chunk.unlink()
            recorded = None
        if recorded is not None and recorded != json.loads(json.dumps(identity)):
            raise ValueError(
                f"{cache} holds samples of another model or configuration: use another --out "
                "or delete that folder"
            )
        if recorded is None:
            atomic_write_text(ident_path, json.dumps(identity, indent=2) + "\n")
    else:
        atomic_write_text(ident_path, json.dumps(identity, indent=2) + "\n")
    threads = torch.get_num_threads()
    t_data = time.perf_counter()
    splits = {}
    for split, k, n in (("train", 0, cfg.n_train), ("calib", 1, cfg.n_calib),
                        ("test", 2, cfg.n_test)):
        splits[split] = _collect(model, spec, cfg, split, cfg.seed + k, n, cache, progress,
                                 say)
    t_head = time.perf_counter()
    head, history = _fit_head(splits["train"], splits["calib"], spec, cfg, progress)
    mask = _mode_mask(spec)
    raw_ca = _raw_sigma(head, splits["calib"])
    err_ca = _residuals(splits["calib"], spec)
    scale = np.ones(spec.n_outputs)
    for col in np.flatnonzero(mask):
        scale[col] = fit_scale(err_ca[:, col], raw_ca[:, col])
    with torch.no_grad():
        head.sigma_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
    test = splits["test"]
    err_te = _residuals(test, spec)
    raw_te = _raw_sigma(head, test)
    strength = strength_rad(test["coeffs"], spec)
    report = coverage_report(err_te, scale * raw_te, strength, spec)
    uncal = coverage_report(err_te, raw_te, strength, spec)
    single = fit_scale(err_ca[:, mask], raw_ca[:, mask])
    one = coverage_report(err_te, single * raw_te, strength, spec)
    report["uncalibrated"] = {k: uncal[k] for k in ("coverage_1sigma", "coverage_2sigma", "nll")}
    report["single_temperature"] = {
        "sigma_scale": single,
        **{k: one[k] for k in ("coverage_1sigma", "coverage_2sigma", "nll")},
        "per_parity": {k: v["coverage_1sigma"] for k, v in one["per_parity"].items()},
        "per_mode_range": [min(min(x for x in v if x is not None)
                               for v in one["per_mode"].values()),
                           max(max(x for x in v if x is not None)
                               for v in one["per_mode"].values())],
    }
    report["sigma_scale"] = [float(v) for v in scale]
    t_end = time.perf_counter()
    meta = {
        "model_weights_sha256": model_sha,
        "model": str(model_path),  # as given: a shipped name stays a name
        "outputs": list(spec.outputs),
        "n_modes": spec.n_modes,
        "method": "post-hoc Gaussian NLL variance head on the frozen network's penultimate "
                  "features and outputs; a temperature per mode fitted on a calibration split",
        "calibration": {
            "split": {"n_test": cfg.n_test, "seed": cfg.seed + 2},
            **{k: report[k] for k in ("coverage_1sigma", "coverage_2sigma", "target_1sigma",
                                      "nll", "nll_constant_sigma", "sigma_scale")},
            "per_bin": [{k: b.get(k) for k in ("rms_lo_rad", "rms_hi_rad", "n",
                                                "coverage_1sigma")} for b in report["per_bin"]],
        },
        "training": {
            "config": asdict(cfg), "software_version": __version__,
            "torch_threads": threads,
            "wall_time_s": {"samples": t_head - t_data, "head": t_end - t_head,
                            "total": t_end - t0},
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
    }
    save_uncertainty(head, meta, out)
    if attach:
        save_uncertainty(head, meta, path)
    full = {"model": str(path), "preset": spec.preset, **report, "history": history,
            "wall_time_s": meta["training"]["wall_time_s"], "config": asdict(cfg)}
    atomic_write_text(out / "uncertainty-report.json",
                      json.dumps(full, indent=2, allow_nan=False) + "\n")
    if figure is not None:
        uncertainty_figure(err_te, scale * raw_te, strength, spec, report, figure,
                           title=f"{path.name}: variance head, {cfg.n_test} held-out samples")
    if not keep_cache:
        shutil.rmtree(cache, ignore_errors=True)
    return UncertaintyResult(head, meta, full, out, history)


# ------------------------------------------------------------------------------ figure
def _log_ticks(axis: Any) -> None:
    """Log axis ticks at 1, 2, 5 x 10^k, labelled as plain numbers."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FormatStrFormatter("%g"))
    axis.set_minor_formatter(NullFormatter())


def uncertainty_figure(
    error: np.ndarray,
    sigma: np.ndarray,
    strength: np.ndarray,
    spec: ModelSpec,
    report: dict[str, Any],
    path: str | os.PathLike[str],
    *,
    title: str = "",
) -> None:
    """Reliability figure: RMS error against predicted sigma, coverage against nominal, per bin.

    Matplotlib's object API on an Agg canvas (no pyplot, no global backend change).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    mask = _mode_mask(spec)
    e = np.abs(np.asarray(error, dtype=float)[:, mask]).ravel()
    s = np.asarray(sigma, dtype=float)[:, mask].ravel()
    fig = Figure(figsize=(13, 4), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    edges = np.quantile(s, np.linspace(0, 1, 16))
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(edges) - 2)
    groups = [k for k in range(len(edges) - 1) if np.any(idx == k)]
    ms = [float(np.median(s[idx == k])) for k in groups]
    mq = [float(np.quantile(e[idx == k], COVERAGE_1SIGMA)) for k in groups]
    me = [float(np.sqrt(np.mean(e[idx == k] ** 2))) for k in groups]
    lim = [min(*ms, *mq) * 0.8, max(*ms, *me) * 1.2]
    ax1.plot(lim, lim, color="0.6", lw=1, label="ideal")
    ax1.plot(ms, mq, "o-", label="68.3 % quantile of |error|")
    ax1.plot(ms, me, "s--", ms=4, color="C1", label="RMS error (heavy tails lift it)")
    ax1.set(xscale="log", yscale="log", xlabel="predicted sigma (rad, median of 15 bins)",
            ylabel="observed error in the bin (rad)", title="reliability")
    for axis in (ax1.xaxis, ax1.yaxis):
        _log_ticks(axis)
    ax1.legend(fontsize=8)
    k = np.linspace(0.1, 3, 30)
    nominal = [math.erf(v / math.sqrt(2)) for v in k]
    observed = [float(np.mean(e <= v * s)) for v in k]
    ax2.plot(nominal, nominal, color="0.6", lw=1, label="ideal (Gaussian)")
    ax2.plot(nominal, observed, "-", label="held-out")
    ax2.plot([COVERAGE_1SIGMA], [report["coverage_1sigma"]], "o", color="C3",
             label=f"+/-1 sigma: {100 * report['coverage_1sigma']:.1f} %")
    ax2.set(xlabel="nominal coverage of +/-k sigma", ylabel="observed coverage",
            title="coverage")
    ax2.legend(fontsize=8)
    bins = [b for b in report["per_bin"] if b.get("n")]
    labels = [f"{b['rms_lo_rad']:g}-{b['rms_hi_rad']:g}\n(n={b['n']})" for b in bins]
    x = np.arange(len(bins))
    ax3.bar(x, [b["coverage_1sigma"] for b in bins], color="C0", label="+/-1 sigma")
    ax3.axhline(COVERAGE_1SIGMA, color="C3", lw=1, label="68.3 %")
    ax3b = ax3.twinx()
    ax3b.plot(x, [b["rms_error_rad"] for b in bins], "k.-", label="RMS error")
    ax3b.plot(x, [b["rms_sigma_rad"] for b in bins], "kx--", label="RMS sigma")
    ax3b.set(yscale="log", ylabel="rad")
    _log_ticks(ax3b.yaxis)
    ax3b.legend(fontsize=8, loc="lower right")
    ax3.set_xticks(x, labels, fontsize=7)
    ax3.set(ylim=(0, 1), xlabel="aberration strength (rad RMS)", ylabel="coverage",
            title="per strength bin")
    ax3.legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()  # written at once: never a half-drawn figure in place of the last one
    fig.savefig(buf, format=Path(path).suffix.lstrip(".").lower() or "png", dpi=110)
    atomic_write_bytes(Path(path), buf.getvalue())
