"""Which sensorless search should the hybrid correction run? Measured on the simulated rig.

Usage::

    python benchmarks/bench_hybrid_search.py [--n 8] [--first-seed 6000]
        [--json benchmarks/results/hybrid_search.json] [--figure docs/images/hybrid_search.png]

For each development sample (mirror under a 0.5 mm layer, recipe and smooth spectra at 1.0 and
1.5 rad RMS; seeds ``first_seed ..``, not the held-out seeds of ``bench_robustness.py``) the
hybrid's first step is taken once: one network2 stack, its even modes applied on the
excitation half, the detection half corrected. From that same state each search then corrects
the blind modes (Z7-Z10, Z16-Z21) on the two-photon detector's frames (``TwoPhoton`` of
``mm_config/reflao_sim.cfg``, shot noise on), stopped after 1, 2 and 3 rounds, and the true
two-photon signal of the result is recorded against the two-photon frames it used:

``modal``
    ``2N + 1`` per round (the classical modal search, log-parabola per mode), bias 0.7 rad.
``curvature_n1``
    ``N + 1`` per round with the curvature calibrated once (``DEFAULT_CURVATURE``).
``curvature_n2``
    ``N + 2`` per round: the same, plus one probe that re-measures the curvature's scale.
``model``
    Least-squares fit of the calibrated quadratic model to all frames, 13 / 25 / 37 frames.

The result's ``summary`` holds per search and stopping point the median frames and the median,
quartiles and minimum of the two-photon signal after, over all samples and per cell.

``--variants`` runs instead the whole hybrid (``hybrid_correct``, 45 frames) on the same samples
with one choice changed at a time (``VARIANTS``: no last network shot, the detection half left
alone, the search warm-started from the network's odd estimate, no guard frames) and stores
``variants`` / ``variants_summary``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

CELLS = [("recipe", 1.0), ("recipe", 1.5), ("smooth", 1.0), ("smooth", 1.5)]
SEARCHES = {  # name: [(label, kwargs of the search) for each stopping point]
    "modal": [("1 round", {"rounds": 1}), ("2 rounds", {"rounds": 2})],
    "curvature_n1": [(f"{r} rounds", {"rounds": r, "fit_scale": False}) for r in (1, 2, 3)],
    "curvature_n2": [(f"{r} rounds", {"rounds": r, "fit_scale": True}) for r in (1, 2, 3)],
    "model": [(f"{f} frames", {"max_measurements": f}) for f in (13, 25, 37)],
}


VARIANTS = {  # name: keyword arguments of hybrid_correct changed from its defaults
    "default": {},
    "no_final_shot": {"final_shot": False},
    "detection_left": {"detection": False},
    "warm_start": {"warm_start": True},
    "no_guard": {"guard": False},
}


def run_variants(args: argparse.Namespace, result: dict[str, Any], path: Path) -> None:
    """The whole hybrid with one choice changed at a time (see the module docstring)."""
    import torch
    from bench_robustness import Rig, _save

    from napari_reflao.correction import Corrector, TwoPhotonSignal, hybrid_correct

    torch.set_num_threads(2)
    rig = Rig(args.config)
    rows = result.setdefault("variants", {})
    try:
        corr = Corrector.from_model(rig.mic, "network2", mode="mirror")
        for spectrum, rms in CELLS:
            for seed in range(args.first_seed, args.first_seed + args.n):
                key = f"layer/{spectrum}/{rms:g}/{seed}"
                row = rows.get(key, {"spectrum": spectrum, "rms_rad": rms, "seed": seed})
                todo = [v for v in VARIANTS if v not in row]
                if not todo:
                    continue
                rig.set_sample("layer", spectrum, rms, seed)
                row["before"] = rig.focus(None)[1]
                for name in todo:
                    rig.mic.display(None, None)
                    # the curvature search throughout (the default when this was measured;
                    # search="auto" now fits the bead images too): one choice changed at a time
                    res = hybrid_correct(corr, TwoPhotonSignal(rig.mic),
                                         **{"search": "curvature", **VARIANTS[name]})
                    row[name] = {"two_photon": rig.focus(res.correction_rad)[1],
                                 "frames": res.counts.frames}
                rows[key] = row
                _save(path, result)
                print(key, {v: round(row[v]["two_photon"], 3) for v in VARIANTS}, flush=True)
    finally:
        rig.mic.close()


def summarise_variants(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s, r in [("all", None), *CELLS]:
        grp = [x for x in rows if r is None or (x["spectrum"], x["rms_rad"]) == (s, r)]
        if not grp:
            continue
        cell: dict[str, Any] = {"n": len(grp)}
        for v in VARIANTS:
            t = np.array([x[v]["two_photon"] for x in grp if v in x])
            cell[v] = {"median": float(np.median(t)), "min": float(t.min()),
                       "frames_max": int(max(x[v]["frames"] for x in grp if v in x)),
                       "worse_than_before": float(np.mean(
                           [x[v]["two_photon"] < x["before"] for x in grp if v in x]))}
        out["all" if r is None else f"{s}/{r:g}"] = cell
    return out


def run_search(name: str, signal: Any, start: np.ndarray, kwargs: dict[str, Any]) -> Any:
    from napari_reflao.correction._hybrid import BLIND_MODES, DEFAULT_CURVATURE
    from napari_reflao.correction._search import curvature_sensorless, model_sensorless
    from napari_reflao.correction._sensorless import modal_sensorless

    k = np.full(start.size, np.nan)
    for j, v in DEFAULT_CURVATURE.items():
        k[j - 1] = v
    modes = list(BLIND_MODES)
    if name == "modal":
        return modal_sensorless(signal, start.size, modes, bias_rad=0.7, start_rad=start,
                                **kwargs)
    if name.startswith("curvature"):
        return curvature_sensorless(signal, k, start.size, modes, bias_rad=0.7,
                                    start_rad=start, **kwargs)
    return model_sensorless(signal, k, start.size, modes, bias_rad=0.7, start_rad=start,
                            **kwargs)


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    groups = {"all": rows, **{f"{s}/{r:g}": [x for x in rows if (x["spectrum"], x["rms_rad"])
                                             == (s, r)] for s, r in CELLS}}
    for gname, grp in groups.items():
        if not grp:
            continue
        g: dict[str, Any] = {"n": len(grp),
                             "after_network": float(np.median([x["after_network"]
                                                               for x in grp]))}
        for name, points in SEARCHES.items():
            for label, _ in points:
                key = f"{name}/{label}"
                t = np.array([x[key]["two_photon"] for x in grp])
                f = np.array([x[key]["frames"] for x in grp])
                g[key] = {"frames_median": float(np.median(f)), "frames_max": int(f.max()),
                          "median": float(np.median(t)), "q1": float(np.quantile(t, 0.25)),
                          "q3": float(np.quantile(t, 0.75)), "min": float(t.min())}
        out[gname] = g
    return out


def figure(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(19, 3.8), sharey=True)
    colours = {"modal": "C3", "curvature_n1": "C0", "curvature_n2": "C2", "model": "C1"}
    for ax, gname in zip(axes, ["all"] + [f"{s}/{r:g}" for s, r in CELLS], strict=True):
        g = summary.get(gname)
        if g is None:
            continue
        ax.axhline(g["after_network"], color="0.5", lw=1, ls=":", label="network shot only")
        for name, points in SEARCHES.items():
            xs = [g[f"{name}/{label}"]["frames_median"] for label, _ in points]
            ys = [g[f"{name}/{label}"]["median"] for label, _ in points]
            lo = [g[f"{name}/{label}"]["q1"] for label, _ in points]
            hi = [g[f"{name}/{label}"]["q3"] for label, _ in points]
            ax.plot(xs, ys, "-o", color=colours[name], label=name, ms=4)
            ax.fill_between(xs, lo, hi, color=colours[name], alpha=0.12)
        ax.axhline(0.8, color="k", lw=0.5, ls="-.")
        ax.set_title(("all samples" if gname == "all" else gname.replace("/", ", ") + " rad")
                     + f" (n = {g['n']})", fontsize=9)
        ax.set_xlabel("two-photon frames of the search")
        ax.grid(alpha=0.3)
        ax.set_ylim(0, 1.02)
    axes[0].set_ylabel("two-photon signal after (median, quartiles)")
    axes[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--n", type=int, default=8, help="samples per cell")
    p.add_argument("--first-seed", type=int, default=6000)
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "hybrid_search.json"))
    p.add_argument("--figure", default=str(ROOT / "docs" / "images" / "hybrid_search.png"))
    p.add_argument("--summary-only", action="store_true")
    p.add_argument("--variants", action="store_true",
                   help="run the whole hybrid with one choice changed at a time instead")
    args = p.parse_args()
    path = Path(args.json)
    result: dict[str, Any] = (json.loads(path.read_text()) if path.exists()
                              else {"rows": {}})
    if args.variants:
        if not args.summary_only:
            run_variants(args, result, path)
        result["variants_summary"] = summarise_variants(list(result["variants"].values()))
        path.write_text(json.dumps(result, indent=1) + "\n")
        for gname, g in result["variants_summary"].items():
            print(f"{gname} (n={g['n']}): " + ", ".join(
                f"{v} {g[v]['median']:.3f} (min {g[v]['min']:.3f}, <= {g[v]['frames_max']} fr, "
                f"worse {100 * g[v]['worse_than_before']:.0f} %)" for v in VARIANTS))
        return
    if not args.summary_only:
        import torch
        from bench_robustness import Rig, _save

        from napari_reflao.correction import Corrector
        from napari_reflao.correction._hybrid import apply_visible
        from napari_reflao.correction._twophoton import TwoPhotonSignal

        torch.set_num_threads(2)
        rig = Rig(args.config)
        result["machine"] = (f"{platform.node()} {platform.processor() or platform.machine()}, "
                             f"{os.cpu_count()} CPUs")
        result["date"] = time.strftime("%Y-%m-%d")
        t_start = time.perf_counter()
        try:
            corr = Corrector.from_model(rig.mic, "network2", mode="mirror")
            for spectrum, rms in CELLS:
                for seed in range(args.first_seed, args.first_seed + args.n):
                    key = f"layer/{spectrum}/{rms:g}/{seed}"
                    if key in result["rows"]:
                        continue
                    rig.set_sample("layer", spectrum, rms, seed)
                    row: dict[str, Any] = {"spectrum": spectrum, "rms_rad": rms, "seed": seed,
                                           "before": rig.focus(None)[1]}
                    rig.mic.display(None, None)
                    est = corr.estimate(corr.acquire(None))
                    apply_visible(corr, est, detection=True)
                    exc, det = corr.exc_rad, corr.det_rad
                    row["after_network"] = rig.focus(exc)[1]
                    for name, points in SEARCHES.items():
                        for label, kwargs in points:
                            rig.mic.display(exc, det)
                            signal = TwoPhotonSignal(rig.mic)
                            res = run_search(name, signal, exc, kwargs)
                            row[f"{name}/{label}"] = {
                                "two_photon": rig.focus(res.correction_rad)[1],
                                "frames": res.measurements}
                    result["rows"][key] = row
                    _save(path, result)
                    print(f"{key}: network {row['after_network']:.3f}, "
                          + ", ".join(f"{n} {row[n + '/' + pts[-1][0]]['two_photon']:.3f}"
                                      for n, pts in SEARCHES.items())
                          + f" ({time.perf_counter() - t_start:.0f} s)", flush=True)
        finally:
            rig.mic.close()
    result["summary"] = summarise(list(result["rows"].values()))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    figure(result["summary"], Path(args.figure))
    for gname, g in result["summary"].items():
        print(f"{gname} (n={g['n']}): network only {g['after_network']:.3f}")
        for name, points in SEARCHES.items():
            print("  " + name + ": " + ", ".join(
                f"{label} {g[f'{name}/{label}']['frames_median']:.0f} fr -> "
                f"{g[f'{name}/{label}']['median']:.3f} (min {g[f'{name}/{label}']['min']:.3f})"
                for label, _ in points))


if __name__ == "__main__":
    main()
