"""What does Network 1 separate on a mirror, and what does the separation rest on? (issue 17 item 4)

On a plane mirror at focus the ideal instrument shows the cameras only the combined return phase
``s = P c_exc + c_det`` (``P = diag((-1)^m)``, the mirror's point inversion; docs/sensing.md).
What is left to tell the paths apart is the difference ``d = P c_exc - c_det``: any estimate of
``c_exc = P (s + d) / 2`` and ``c_det = (s - d) / 2`` that is better than ``d = 0`` has found
information about ``d``. It can come from two places only:

1. the instrument: the typical rig's imperfections (SLM halves mis-registered by 1-3 % of the
   pupil, an excitation SLM 25 mm off the conjugate plane) break the symmetry weakly;
2. the prior: every recipe vector is a signed permutation of one harmonic sequence 1.5 pi / n,
   so ``s_j = +-a +- b`` with ``a``, ``b`` from a small discrete set may be decodable, and the
   fixed norm per path constrains the split.

The experiment crosses both: held-out independent pairs drawn from

- ``recipe``: exactly what Network 1 was trained on (the recipe at scale 0.25, 1.494 rad RMS
  per path);
- ``jittered``: the same vectors with every magnitude multiplied by a log-uniform factor in
  [1/2, 2] and the path rescaled to its old norm: the same envelope, order and signs, but
  continuous magnitudes (no discrete set, no harmonic identity);
- ``smooth``: a smooth spectrum falling with radial order, no tip/tilt, 1.494 rad RMS per path
  (``reflao simulate --strength fixed:1.494 --spectra smooth``), what a sample brings;

each rendered on the rig the model was trained on (``typical``) and on the ideal instrument
(``ideal``: the stack is then exactly a function of ``s``). Per condition and parity it reports
the MAE of the predicted excitation and detection (radians per coefficient over Z2..ZJ), of the
sum and of the difference, the error of doing nothing, and the *sum-only* estimate
``c_exc = P s_hat / 2``, ``c_det = s_hat / 2`` built from the network's own sum: the best a
network that reads only ``s`` can do for a prior symmetric in the two paths. The fraction of the
difference's variance the network explains, ``1 - sum (d_hat - d)^2 / sum d^2``, is the
verdict: 0 = no separation, 1 = perfect.

Usage::

    python benchmarks/network1_separation.py [--model network1] [--n 500] [--seed 17000]
        [--json benchmarks/results/network1-separation.json]
        [--figure docs/images/paper/separation.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
DRAWS = ("recipe", "jittered", "smooth")
RIGS = ("typical", "ideal")
RMS_RAD = 1.494  # the recipe at scale 0.25 over Z1..Z28 (datasets.recipe_rms), radians RMS per path


def _jitter(c: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Recipe vectors ``(n, 2, J)`` with continuous magnitudes and each path's norm kept."""
    f = np.exp(rng.uniform(np.log(0.5), np.log(2.0), size=c.shape))
    out = c * f
    out[..., 0] = 0.0
    old = np.linalg.norm(c[..., 1:], axis=-1, keepdims=True)
    new = np.linalg.norm(out[..., 1:], axis=-1, keepdims=True)
    return out * np.where(new > 0, old / np.where(new > 0, new, 1.0), 0.0)


def coefficients(draw: str, n: int, seed: int, n_modes: int) -> np.ndarray:
    """Held-out independent pairs ``(n, 2, J)`` (rows exc, det; radians) of one draw."""
    from napari_reflao.datasets import Draw, draw_modulations

    if draw == "smooth":
        return draw_modulations("independent", seed, 0, n, n_modes, 0.25,
                                draw=Draw("fixed", low_rad=RMS_RAD, high_rad=RMS_RAD,
                                          spectra=("smooth",)))
    c = draw_modulations("independent", seed, 0, n, n_modes, 0.25)
    if draw == "jittered":
        c = _jitter(c, np.random.default_rng([seed, 1]))
    return c


def _mae(a: np.ndarray, b: np.ndarray, cols: np.ndarray) -> float:
    return float(np.mean(np.abs(a[:, cols] - b[:, cols])))


def analyse(pred_exc: np.ndarray, pred_det: np.ndarray, c: np.ndarray) -> dict[str, Any]:
    """Errors per parity of predictions ``(n, J)`` against true pairs ``c`` ``(n, 2, J)`` (radians).

    Returns, per parity (``all``, ``even``, ``odd``; Z2..ZJ): MAE of exc, det, the sum
    ``P exc + det``, the difference ``P exc - det``; the same for doing nothing and for the
    sum-only split of the network's sum; and ``diff_explained`` (fraction of the difference's
    variance the network's difference explains; 0 = none).
    """
    from napari_reflao.optics.zernike import parity_vector

    j = c.shape[2]
    p = parity_vector(j)
    exc, det = c[:, 0], c[:, 1]
    s, d = p * exc + det, p * exc - det
    s_hat, d_hat = p * pred_exc + pred_det, p * pred_exc - pred_det
    out: dict[str, Any] = {}
    for name, sel in (("all", p != 0), ("even", p > 0), ("odd", p < 0)):
        cols = np.flatnonzero(sel)
        cols = cols[cols > 0]  # no piston
        zero = np.zeros_like(exc)
        out[name] = {
            "exc_mae": _mae(pred_exc, exc, cols),
            "det_mae": _mae(pred_det, det, cols),
            "sum_mae": _mae(s_hat, s, cols),
            "diff_mae": _mae(d_hat, d, cols),
            "zero_exc_mae": _mae(zero, exc, cols),
            "zero_det_mae": _mae(zero, det, cols),
            "zero_diff_mae": _mae(zero, d, cols),
            "sum_only_exc_mae": _mae(p * s_hat / 2, exc, cols),
            "sum_only_det_mae": _mae(s_hat / 2, det, cols),
            "diff_explained": float(1.0 - np.sum((d_hat[:, cols] - d[:, cols]) ** 2)
                                    / np.sum(d[:, cols] ** 2)),
        }
    return out


def run(model_name: str, n: int, seed: int, batch: int = 32) -> dict[str, Any]:
    """Render every condition, predict with ``model_name``, analyse. See the module docstring."""
    import torch

    from napari_reflao.network import load_model, predict
    from napari_reflao.optics import ForwardModel, Imperfections
    from napari_reflao.training import SimulatorSource

    model, spec = load_model(model_name)
    if spec.outputs != ("exc", "det"):
        raise SystemExit(f"{model_name} predicts {spec.outputs}; the experiment needs exc and det")
    sim = SimulatorSource.from_optical_params(spec.optical_params, "independent", spec.n_modes,
                                              seed=seed, val_size=1)
    rigs = {"typical": sim.imperfections, "ideal": Imperfections.none()}
    results: dict[str, Any] = {}
    for draw in DRAWS:
        c = coefficients(draw, n, seed, spec.n_modes)
        rms = np.linalg.norm(c[..., 1:], axis=-1)
        for rig in RIGS:
            t0 = time.perf_counter()
            fm = ForwardModel(sim.params, rigs[rig], spec.n_modes, backend="torch",
                              device=torch.device("cpu"))
            pe, pd = [], []
            for lo in range(0, n, batch):
                cc = c[lo:lo + batch]
                stacks = fm.stacks(cc[:, 0], cc[:, 1], sim.sample, sim.camera, rng=[seed, lo])
                out = predict(model, spec, stacks, uncertainty=False)
                pe.append(out["exc"])
                pd.append(out["det"])
            res = analyse(np.concatenate(pe), np.concatenate(pd), c)
            res["rms_rad_median"] = float(np.median(rms))
            res["seconds"] = round(time.perf_counter() - t0, 1)
            results[f"{draw}/{rig}"] = res
            a = res["all"]
            print(f"{draw:>8} {rig:>7}: exc {a['exc_mae']:.3f} "
                  f"(sum-only {a['sum_only_exc_mae']:.3f}, zero {a['zero_exc_mae']:.3f}) "
                  f"det {a['det_mae']:.3f} "
                  f"(sum-only {a['sum_only_det_mae']:.3f}); sum {a['sum_mae']:.3f}, "
                  f"difference explained {a['diff_explained']:.2f} (even "
                  f"{res['even']['diff_explained']:.2f}, odd {res['odd']['diff_explained']:.2f})"
                  f" [{res['seconds']} s]", flush=True)
    return {
        "model": model_name, "n": n, "seed": seed, "n_modes": spec.n_modes,
        "rms_rad": RMS_RAD, "conditions": results,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
    }


def figure(result: dict[str, Any], path: str | Path) -> None:
    """Bars per condition: the network's excitation MAE against the sum-only split and doing
    nothing, per parity; and the fraction of the difference explained."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    conds = list(result["conditions"])
    x = np.arange(len(conds))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4), constrained_layout=True)
    for ax, parity in zip(axes[:2], ("even", "odd"), strict=True):
        rows = [result["conditions"][k][parity] for k in conds]
        for off, key, label in ((-0.27, "exc_mae", "network (exc)"),
                                (0.0, "sum_only_exc_mae", "sum-only split of its sum"),
                                (0.27, "zero_exc_mae", "doing nothing")):
            ax.bar(x + off, [r[key] for r in rows], 0.26, label=label)
        ax.set_xticks(x, [k.replace("/", "\n") for k in conds])
        ax.set_ylim(0, 1.35 * max(r["zero_exc_mae"] for r in rows))  # room for the legend
        ax.set_ylabel("excitation MAE (rad per coefficient)")
        ax.set_title(f"{parity} m modes: excitation error")
        ax.legend(fontsize=6.5, loc="upper left", ncols=3)
    ax = axes[2]
    for off, parity in ((-0.27, "all"), (0.0, "even"), (0.27, "odd")):
        ax.bar(x + off, [result["conditions"][k][parity]["diff_explained"] for k in conds], 0.26,
               label=parity)
    ax.axhline(0, color="k", lw=0.8)
    ax.axhline(1, color="k", lw=0.5, ls=":")
    lowest = min(result["conditions"][k][p]["diff_explained"] for k in conds
                 for p in ("all", "even", "odd"))
    ax.set_ylim(min(-0.05, lowest - 0.02), 1.05)  # on the scale of perfect separation
    for i, k in enumerate(conds):
        ax.annotate(f"{result['conditions'][k]['all']['diff_explained']:+.3f}", (x[i], 0.08),
                    ha="center", fontsize=7)
    ax.set_xticks(x, [k.replace("/", "\n") for k in conds])
    ax.set_ylabel("fraction of P exc - det explained")
    ax.set_title("separation (0: none, 1: perfect)")
    ax.legend(fontsize=8)
    fig.suptitle(f"{result['model']} on independent pairs, {result['rms_rad']} rad RMS per path, "
                 f"n = {result['n']} per condition (held-out seed {result['seed']})")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="network1")
    ap.add_argument("--n", type=int, default=500, help="samples per condition (default 500)")
    ap.add_argument("--seed", type=int, default=17000, help="held-out seed (default 17000)")
    ap.add_argument("--json", default=str(RESULTS / "network1-separation.json"))
    ap.add_argument("--figure", default=None, help="also write the figure (PNG)")
    ap.add_argument("--redraw", action="store_true",
                    help="only redraw --figure from --json (no rendering)")
    a = ap.parse_args(argv)
    if a.redraw:
        result = json.loads(Path(a.json).read_text())
    else:
        if a.n < 2:
            ap.error("--n must be at least 2")
        result = run(a.model, a.n, a.seed)
        Path(a.json).write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {a.json}")
    if a.figure:
        figure(result, a.figure)
        print(f"wrote {a.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
