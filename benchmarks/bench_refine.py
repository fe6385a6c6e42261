"""Time and accuracy of one refinement (issue 25): the forward-model fit of three stacks.

Usage::

    python benchmarks/bench_refine.py [--repeats 5] [--threads 2]
        [--json benchmarks/results/refine.json]

Guide star (point, the return aberration in the pupil) and mirror (a twice-crossed pupil-plane
sample), 28 modes, the default optics (128 px pupil grid, 192 px cameras, fitted on the central
96 px), three 8-bit noisy stacks at -2, 0, +2 um, started 0.15 rad a mode from the truth (a
network's error) at 1.0 and 2.0 rad RMS. Reports the wall time of ``Refiner.refine`` (after one
warm-up fit, which builds the model's constants), its iterations, and the fitted error against
the Fisher sigma.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "refine.json"))
    args = p.parse_args()
    import torch

    from napari_reflao.correction import Refiner
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample
    from napari_reflao.optics.spectra import sample_aberration

    torch.set_num_threads(args.threads)
    fm = ForwardModel(OpticalParams(), Imperfections.typical(), 28)
    t0 = time.perf_counter()
    refiner = Refiner(OpticalParams(), Imperfections.typical(), 28, device=args.device)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    z = (-2.0, 0.0, 2.0)
    rows = []
    for reflector in ("point", "mirror"):
        for rms in (1.0, 2.0):
            for k in range(args.repeats + 1):
                s = sample_aberration(100 + k, "recipe", rms if reflector == "point" else rms / 2)
                sample = (Sample(reflector="point", det_rad=s) if reflector == "point"
                          else Sample(exc_rad=s, det_rad=s))
                truth = s if reflector == "point" else s + _parity() * s  # r = P s + s
                stacks = np.stack([fm.stacks(None, None, _at(sample, v), rng=rng) for v in z])
                start = truth + np.r_[0.0, rng.normal(0.0, 0.15, 27)]
                t = time.perf_counter()
                fit = refiner.refine(stacks, start, reflector=reflector, z_offsets_um=z)
                wall = time.perf_counter() - t
                if k == 0:
                    continue  # warm-up
                err = fit.return_rad[1:] - truth[1:]
                rows.append({"reflector": reflector, "rms_rad": rms, "wall_s": wall,
                             "iterations": fit.iterations, "evaluations": fit.evaluations,
                             "rms_error_rad": float(np.sqrt(np.mean(err**2))),
                             "median_sigma_rad": float(np.median(fit.sigma_rad[1:])),
                             "reduced_chi2": fit.reduced_chi2})
    out = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                      f"{os.cpu_count()} CPUs, torch {torch.__version__} "
                      f"{args.threads} threads, {args.device}",
           "date": time.strftime("%Y-%m-%d"), "build_s": build_s, "rows": rows}
    Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"{out['machine']}; building the refiner {build_s:.2f} s")
    for reflector in ("point", "mirror"):
        for rms in (1.0, 2.0):
            r = [x for x in rows if x["reflector"] == reflector and x["rms_rad"] == rms]
            w = np.array([x["wall_s"] for x in r])
            print(f"{reflector:6s} {rms:.1f} rad: wall {np.median(w):.3f} s "
                  f"[{w.min():.3f}, {w.max():.3f}], iterations "
                  f"{np.median([x['iterations'] for x in r]):.0f}, error "
                  f"{np.median([x['rms_error_rad'] for x in r]):.4f} rad (Fisher sigma "
                  f"{np.median([x['median_sigma_rad'] for x in r]):.4f}), chi2 "
                  f"{np.median([x['reduced_chi2'] for x in r]):.2f}")


def _parity() -> np.ndarray:
    from napari_reflao.optics import parity_vector

    return parity_vector(28)


def _at(sample, z):  # type: ignore[no-untyped-def]
    from dataclasses import replace

    return replace(sample, mirror_z_um=z)


if __name__ == "__main__":
    main()
