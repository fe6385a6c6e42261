"""What limits the correction on a drawn rig: the same samples with ideal knowledge (issue 26).

Usage::

    python benchmarks/rig_limits.py --rig 2602 [--seeds 9400 9401 9402]
        [--fitted benchmarks/results/rig.json]

For one rig of ``draw_rig(seed)`` the default correction (mirror under a layer:
``hybrid+refine``; guide stars: ``loop_search_45+refine``; recipe spectrum, 1.0 rad RMS) runs
on held-out samples with the corrector modelling, in turn:

``truth``
    the rig's true profile (an ideal calibration);
``fitted+true exc``
    the profile ``bench_rig.py`` fitted (from ``--fitted``), its excitation aberration
    replaced by the true one;
``exc registration typical`` / ``det registration typical``
    the true profile with one half's registration set to typical -- on the bench too: what the
    rig would give were that half aligned like the simulator's.

Each shows the profile's system correction (``Microscope.use_rig``). One line per variant and
case: the two-photon signal after, per sample.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_rig import METHOD  # noqa: E402
from bench_robustness import Rig, run_sample  # noqa: E402

REGISTRATION = ("shift_x", "shift_y", "scale", "rotation_deg")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--rig", type=int, default=2602)
    p.add_argument("--seeds", type=int, nargs="+", default=[9400, 9401, 9402])
    p.add_argument("--fitted", default=str(ROOT / "benchmarks" / "results" / "rig.json"))
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    import torch

    from napari_reflao.correction import Corrector
    from napari_reflao.optics import RigProfile, draw_rig

    torch.set_num_threads(args.threads)
    truth, typical = draw_rig(args.rig), RigProfile.typical()
    variants = {"truth": truth}
    fitted_path = Path(args.fitted)
    if fitted_path.is_file():
        rec = json.loads(fitted_path.read_text())["rigs"].get(str(args.rig))
        if rec is not None:
            fitted = RigProfile.from_plain(rec["profile"])
            true_exc = np.zeros(28)
            e = np.asarray(truth.imperfections.exc_static_rad, dtype=float)
            true_exc[: e.size] = e
            variants["fitted+true exc"] = fitted.with_excitation_static(
                true_exc, modes=tuple(range(5, 16)))
    for half in ("exc", "det"):
        names = [f"{half}_registration.{a}" for a in REGISTRATION]
        variants[f"{half} registration typical"] = truth.with_values(
            {n: typical.value(n) for n in names})
    rig = Rig(args.config)
    folder = Path(tempfile.mkdtemp(prefix="rig-limits-"))
    models = {"layer": ("network2", "mirror", {}),
              "guide": ("network3", "guide_star", {"mapping": "point"})}
    try:
        for name, prof in variants.items():
            bench = truth if name == "fitted+true exc" else prof  # what the bench is
            path = bench.save(folder / "bench.rig.json")
            for case, (model, mode, extra) in models.items():
                rig.core.setProperty(rig.label, "RigProfile", str(path))
                corr = Corrector.from_model(rig.mic, model, mode=mode, rig=prof, **extra)
                after = []
                for seed in args.seeds:
                    rig.mic.use_rig(prof)
                    row = run_sample(rig, corr, None, [METHOD[case]],
                                     (case, "recipe", 1.0, seed))
                    after.append(round(row[METHOD[case]]["two_photon_after"], 3))
                print(f"rig {args.rig} {name:<26s} {case:<5s} after {after}", flush=True)
    finally:
        rig.mic.close()


if __name__ == "__main__":
    main()
