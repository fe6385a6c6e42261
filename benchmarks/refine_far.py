"""The refinement far from its optimum: the first stack of the mirror's samples (issue 25).

Usage::

    python benchmarks/refine_far.py [--spectra concentrated recipe] [--rms 2.2]
        [--first-seed 9001] [--n 24] [--json benchmarks/results/refine-far.json]

For each sample of ``bench_robustness.py``'s ``layer`` case (beads on a mirror, the layer 0.5 mm
above them; the same config, seeds and properties, the bench's noise reseeded from the sample's
seed) one focus stack is taken with the SLM flat, as the hybrid correction's first, and
network2's estimate of the return phase is refined by :class:`~napari_reflao.correction.Refiner`
under each setting:

- ``before``: the refinement before session 24 (25 Levenberg-Marquardt steps, no scan; the
  corrector's gate at a reduced chi-square of 2);
- ``steps``: 100 steps, no scan (gate 4);
- ``default``: today's (100 steps, the scan among the restarts, gate 4).

Per sample and setting it records the fit's error against the layer's return phase (rad RMS
over Z4..ZJ of ``r / 2``: the even modes of the layer as a pupil phase, crossed twice), its
reduced chi-square, its starts and wall time, and the two-photon signal with the even part that
the corrector would apply (the fit's if it passes the gate, else the network's) -- the start the
two-photon search of the odd modes gets, against the same with the layer's own even part.
Resumable: a re-run skips the samples the JSON holds.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "refine-far.json"
SETTINGS = {  # name: (Refiner attributes, the corrector's chi-square gate)
    "before": ({"max_iterations": 25, "scan_span_rad": 0.0}, 2.0),
    "steps": ({"max_iterations": 100, "scan_span_rad": 0.0}, 4.0),
    "default": ({}, None),
}


def run_sample(rig, corrector, spectrum: str, rms: float, seed: int) -> dict:
    """Every setting's refinement of the first stack of one sample (see the module's text)."""
    from napari_reflao.optics.zernike import parity_vector

    n = corrector.n_modes
    par = parity_vector(n)
    rig.set_sample("layer", spectrum, rms, seed)
    rig.bench.reseed(seed)
    layer = np.zeros(n)
    lay = np.asarray(rig.bench.sample.layer_rad, dtype=float)[:n]
    layer[: lay.size] = lay
    layer[:3] = 0.0
    truth = (par + 1.0) * layer  # the return phase of the layer as a pupil phase, both passes
    rig.mic.display(None, None)
    stacks = corrector.acquire()
    refiner = corrector.refiner
    corrector.refiner = None
    try:
        est = corrector.estimate(stacks)  # the network alone
    finally:
        corrector.refiner = refiner
    det = np.zeros(n) if est.det_rad is None else np.asarray(est.det_rad, dtype=float)[:n]
    start = par * np.asarray(est.exc_rad, dtype=float)[:n] + det

    def even_2p(r: np.ndarray) -> float:  # the two-photon signal with r's even half applied
        return float(rig.focus(-np.where(par > 0, r / 2.0, 0.0))[1])

    def error(r: np.ndarray) -> float:
        return float(np.sqrt(np.sum((r[3:] - truth[3:]) ** 2)) / 2.0)

    out = {"spectrum": spectrum, "rms_rad": rms, "seed": seed,
           "network": {"error_rad": error(start), "two_photon_even": even_2p(start)},
           "layer_two_photon_even": even_2p(truth),
           "flat_two_photon": float(rig.focus(np.zeros(n))[1])}
    for name, (attrs, gate) in SETTINGS.items():
        r = copy.copy(refiner)
        for key, value in attrs.items():
            setattr(r, key, value)
        gate = corrector.refine_max_chi2 if gate is None else gate
        t0 = time.perf_counter()
        fit = r.refine(stacks, start, reflector="mirror", exc_slm_rad=np.zeros(n),
                       det_slm_rad=np.zeros(n))
        wall = time.perf_counter() - t0
        passed = fit.reduced_chi2 <= gate
        out[name] = {"error_rad": error(fit.return_rad), "reduced_chi2": fit.reduced_chi2,
                     "starts": fit.starts, "iterations": fit.iterations, "wall_s": wall,
                     "passed_gate": bool(passed),
                     "two_photon_even": even_2p(fit.return_rad) if passed
                     else out["network"]["two_photon_even"]}
    return out


def summarise(rows: dict) -> dict:
    """Per cell and setting: median error, fits within 0.2 rad, median two-photon of the even
    correction, median and largest wall time."""
    cells: dict[str, dict] = {}
    for row in rows.values():
        cell = cells.setdefault(f"{row['spectrum']}/{row['rms_rad']:g}", {"rows": []})
        cell["rows"].append(row)
    out = {}
    for key, cell in cells.items():
        rs = cell["rows"]
        out[key] = {"n": len(rs),
                    "layer_two_photon_even": float(np.median([r["layer_two_photon_even"]
                                                              for r in rs]))}
        for name in ("network", *SETTINGS):
            err = np.array([r[name]["error_rad"] for r in rs])
            tp = np.array([r[name]["two_photon_even"] for r in rs])
            out[key][name] = {"median_error_rad": float(np.median(err)),
                              "within_0.2_rad": int(np.sum(err < 0.2)),
                              "median_two_photon_even": float(np.median(tp)),
                              "mean_two_photon_even": float(np.mean(tp))}
            if name != "network":
                wall = np.array([r[name]["wall_s"] for r in rs])
                out[key][name].update(median_wall_s=float(np.median(wall)),
                                      max_wall_s=float(wall.max()))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--spectra", nargs="+", default=["concentrated", "recipe"])
    p.add_argument("--rms", nargs="+", type=float, default=[2.2])
    p.add_argument("--first-seed", type=int, default=9001)
    p.add_argument("--n", type=int, default=24)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=str(DEFAULT_JSON))
    args = p.parse_args()

    import bench_robustness as bench
    import torch

    from napari_reflao.correction import Corrector

    torch.set_num_threads(args.threads)
    path = Path(args.json)
    result = bench._load(path)
    rig = bench.Rig(args.config)
    corrector = Corrector.from_model(rig.mic, "network2", mode="mirror", refine=True)
    result.update(machine=f"{platform.node()} {platform.processor() or platform.machine()}, "
                          f"{os.cpu_count()} CPUs", date=time.strftime("%Y-%m-%d"),
                  threads=args.threads)
    for spectrum in args.spectra:
        for rms in args.rms:
            for seed in range(args.first_seed, args.first_seed + args.n):
                key = f"{spectrum}/{rms:g}/{seed}"
                if key in result["rows"]:
                    continue
                result["rows"][key] = run_sample(rig, corrector, spectrum, rms, seed)
                result["summary"] = summarise(result["rows"])
                bench._save(path, result)
                print(key, {k: round(v["error_rad"], 3) for k, v in result["rows"][key].items()
                            if isinstance(v, dict)}, flush=True)
    print(json.dumps(result.get("summary", {}), indent=1))


if __name__ == "__main__":
    main()
