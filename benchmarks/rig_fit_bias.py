"""Where the rig fit's optimum lies against the truth, in units of its stated sigmas (issue 26).

Usage::

    python benchmarks/rig_fit_bias.py --rig 2601 [--grids 64 128] [--offsets 25 6 40]
        [--no-exc-static] [--flat-beam] [--only PREFIX ...] [--typical]

One set of calibration stacks of ``draw_rig(SEED)`` on a clean mirror (the 37 designed patterns
and 6 held out, as ``calibrate rig`` takes them) is fitted several ways from the typical
profile: on each pupil grid of ``--grids`` and, on the first grid, from each excitation-SLM
distance of ``--offsets`` (mm). Printed: each fit's chi-square and the fraction of parameters
within 1 / 2 stated sigmas of the truth, then per parameter the fitted values, the truth and
``z = (fit - truth) / sigma``. ``--no-exc-static`` takes the excitation's static aberration out
of the truth, ``--flat-beam`` its Gaussian beam: what remains of the bias without them.
``--only PREFIX ...`` makes the truth the typical rig with only the drawn rig's parameters whose
names start so (e.g. ``camera_shift`` or ``exc_registration det_registration``); ``--typical``
the typical rig itself (the fit's start).

Measured on rig 2601 (docs/benchmarks.md, "What the coverage miss is not"): the grid and the
start do not move the optimum; its bias is largest in the beam's apodisation.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_robustness import Rig  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--rig", type=int, nargs="+", default=[2601],
                   help="rig seeds (draw_rig); several: each fitted, then the pooled coverage")
    p.add_argument("--grids", type=int, nargs="+", default=[64])
    p.add_argument("--offsets", type=float, nargs="+", default=[25.0],
                   help="excitation-SLM distances from the conjugate plane to start from (mm)")
    p.add_argument("--no-exc-static", action="store_true")
    p.add_argument("--flat-beam", action="store_true")
    p.add_argument("--only", nargs="+", default=None, metavar="PREFIX",
                   help="the truth: typical, with only these of the drawn rig's parameters")
    p.add_argument("--typical", action="store_true", help="the truth: the typical rig")
    p.add_argument("--exc-static-known", action="store_true",
                   help="the start carries the truth's excitation static aberration (what a "
                        "refit after calibrate_excitation would hold, less its error)")
    p.add_argument("--no-windows", action="store_true",
                   help="fit without the SLM halves' pixel areas (as before 2026-12-24)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    pooled: list[np.ndarray] = []
    for seed in args.rig:
        print(f"rig {seed}", flush=True)
        pooled.append(fit_one(args, seed))
    if len(args.rig) > 1:
        z = np.abs(np.concatenate(pooled))
        print(f"pooled over {len(args.rig)} rigs ({z.size} parameters, first fit of each): "
              f"within 1 / 2 sigma {np.mean(z < 1):.2f} / {np.mean(z < 2):.2f}, worst |z| "
              f"{z.max():.1f}")


def fit_one(args: argparse.Namespace, seed: int) -> np.ndarray:
    """Fit one rig's calibration stacks as ``args`` says; the first fit's z values."""
    from napari_reflao.correction import calibration_patterns, fit_rig_profile, heldout_patterns
    from napari_reflao.optics import RigProfile, draw_rig, parameter_names

    truth = draw_rig(seed)
    if args.typical:
        truth = RigProfile.typical()
    elif args.only:
        names = [q.name for q in parameter_names(truth, static="paths")
                 if q.name.startswith(tuple(args.only))]
        truth = RigProfile.typical().with_values(dict(zip(names, truth.values(names),
                                                          strict=True)))
    if args.no_exc_static:
        truth = truth.with_values({f"exc_static_rad[Z{j}]": 0.0 for j in range(5, 16)})
    if args.flat_beam:
        truth = truth.with_values({"beam_apodisation": 0.0})
    rig = Rig(args.config)
    path = truth.save(Path(tempfile.mkdtemp(prefix="rig-fit-bias-")) / "truth.rig.json")
    try:
        for name, value in (("AberrationRMS_rad", 0.0), ("AberrationScale", 0.0),
                            ("MirrorZ_um", 0.0), ("Reflector", "Mirror"),
                            ("LayerDistance_um", 0.0), ("RigProfile", str(path))):
            rig.core.setProperty(rig.label, name, value)
        rig.mic.set_system_correction(None)
        j = int(np.asarray(rig.mic.exc_rad).size)
        exc, det = calibration_patterns(j)
        h_exc, h_det = heldout_patterns(j, 6)
        stacks = []
        for e, d in zip(np.concatenate([exc, h_exc]), np.concatenate([det, h_det]), strict=True):
            rig.mic.display(e, d)
            stacks.append(np.asarray(rig.mic.snap_stack()))
        s = np.stack(stacks)
        k = exc.shape[0]
        fits = []
        runs = [(g, args.offsets[0]) for g in args.grids]
        runs += [(args.grids[0], off) for off in args.offsets[1:]]
        for grid, off in runs:
            start = RigProfile.typical().with_values({"exc_slm_offset_mm": off})
            if not args.no_windows:  # as calibrate_rig: the halves end where the pixels do
                start = start.with_slm_windows(rig.mic.layout)
            if args.exc_static_known:
                start = start.with_excitation_static(
                    np.asarray(truth.imperfections.exc_static_rad, dtype=float))
            t0 = time.perf_counter()
            out = fit_rig_profile(s[:k], exc, det, start, heldout=(s[k:], h_exc, h_det),
                                  pupil_size_px=grid)
            z = (out.values - truth.values(out.names)) / out.sigma
            fits.append((f"N={grid}, start {off:g} mm", out))
            print(f"N = {grid}, start {off:g} mm: {time.perf_counter() - t0:.0f} s, reduced "
                  f"chi-square {out.reduced_chi2:.5f} (held out {out.heldout_reduced_chi2:.4f}),"
                  f" within 1 / 2 sigma {np.mean(np.abs(z) < 1):.2f} / "
                  f"{np.mean(np.abs(z) < 2):.2f}, worst |z| {np.abs(z).max():.1f}", flush=True)
        names = fits[0][1].names
        true = truth.values(names)
        print("parameter " + " | ".join(label for label, _ in fits) + " | truth | z of each")
        for i, n in enumerate(names):
            vals = [f.values[i] for _, f in fits]
            zs = [(f.values[i] - true[i]) / f.sigma[i] for _, f in fits]
            print(f"  {n:32s} " + " ".join(f"{v:10.4f}" for v in vals) + f" | {true[i]:10.4f} | "
                  + " ".join(f"{v:6.1f}" for v in zs))
        return (fits[0][1].values - true) / fits[0][1].sigma
    finally:
        rig.mic.close()


if __name__ == "__main__":
    main()
