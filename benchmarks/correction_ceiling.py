"""The best any Z_J correction can do: the two-photon signal with the truth known (issue 25).

Usage::

    python benchmarks/correction_ceiling.py [--cases guide layer] [--spectra concentrated recipe]
        [--rms 2.0 2.5] [--first-seed 9300] [--n 10] [--modes 28]
        [--rig 2602] [--json benchmarks/results/ceiling.json]

For each held-out sample of ``bench_robustness.py`` (the same config, seeds and properties), the
excitation SLM pattern ``Z4 .. ZJ`` that maximises the *true* two-photon signal of a plane is
found by L-BFGS on the bench's own optics (its imperfections, the layer at its distance, the
off-conjugate SLM), started from the negated layer drawn through the registration -- an oracle
that knows the sample exactly and takes no frame. No measured correction can beat it with the
same modes, so it is the ceiling a target must respect: a layer 0.5 mm from the focus is not in
the pupil, and a phase-only pattern on the (off-conjugate) SLM cannot undo it exactly.

Printed and written per sample: the true signal with the negated layer shown (``minus_true``)
and with the oracle's pattern (``oracle``); per cell their medians and the oracle's minimum.
Resumable: a re-run skips what the JSON holds. ``--rig SEED`` makes the bench the drawn rig
``draw_rig(SEED)`` (``bench_rig.py``'s rigs; its registrations, static aberrations, camera
planes): the ceiling on that rig, its keys ending ``/rig<SEED>``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def oracle(rig, n_modes: int) -> tuple[float, float]:
    """(signal with the negated layer, signal with the best ``Z4..ZJ`` pattern) of the sample."""
    import torch

    from napari_reflao.optics.differentiable import DifferentiableModel
    from napari_reflao.optics.metrics import _ideal_two_photon_sum
    from napari_reflao.optics.zernike import pupil_to_slm_matrix

    b = rig.bench
    s = b.sample
    layer = np.asarray(s.layer_rad if s.layer_rad is not None else s.exc_rad, dtype=float)
    j_all = max(n_modes, layer.size)
    m = DifferentiableModel(b._true_params(), b._imperfections, j_all)
    k = pupil_to_slm_matrix(b._imperfections.exc_registration, n_modes)
    c0 = -(k @ np.concatenate([layer, np.zeros(max(0, n_modes - layer.size))])[:n_modes])
    c0[:3] = 0.0
    ideal = float(_ideal_two_photon_sum(m.params))
    geometry = type(s)(reflector="mirror", layer_distance_um=s.layer_distance_um)
    lt = m.tensor(np.concatenate([layer, np.zeros(j_all - layer.size)]))
    x = torch.tensor(c0[3:], dtype=torch.float64, requires_grad=True)
    pad = torch.zeros(j_all - n_modes, dtype=torch.float64)

    def signal() -> torch.Tensor:
        c = torch.cat([torch.zeros(3, dtype=torch.float64), x, pad]).to(lt.dtype)
        kw = {"layer_rad": lt} if s.layer_rad is not None else {"exc_rad": lt}
        i = m.excitation_intensity(geometry, exc_slm_rad=c, **kw)
        return (i.double() ** 2).sum() / ideal

    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        v = -signal()
        v.backward()
        return v

    opt.step(closure)
    best = np.zeros(n_modes)
    best[3:] = x.detach().numpy()
    return rig.focus(c0)[1], rig.focus(best)[1]  # judged on the bench's truth


def main() -> None:
    import bench_robustness as br
    import torch

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="+", default=["guide", "layer"], choices=list(br.CASES))
    ap.add_argument("--spectra", nargs="+", default=["concentrated", "recipe"],
                    choices=list(br.SPECTRA))
    ap.add_argument("--rms", type=float, nargs="+", default=[2.0, 2.5])
    ap.add_argument("--first-seed", type=int, default=9300)
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--modes", type=int, default=28)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rig", type=int, default=None,
                    help="the bench made draw_rig(SEED) (default: the typical rig)")
    ap.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "ceiling.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = Path(args.json)
    result = json.loads(path.read_text()) if path.exists() else {"rows": {}}
    rig = br.Rig(args.config)
    suffix = ""
    if args.rig is not None:
        import tempfile

        from napari_reflao.optics import draw_rig

        truth = draw_rig(args.rig).save(Path(tempfile.mkdtemp()) / f"rig-{args.rig}.rig.json")
        rig.core.setProperty(rig.label, "RigProfile", str(truth))
        rig.mic.set_system_correction(None)
        suffix = f"/rig{args.rig}"
    t0 = time.perf_counter()
    try:
        for case in args.cases:
            for spectrum in args.spectra:
                for rms in args.rms:
                    for seed in range(args.first_seed, args.first_seed + args.n):
                        key = f"{br._key(case, spectrum, rms, seed)}/J{args.modes}{suffix}"
                        if key in result["rows"]:
                            continue
                        rig.set_sample(case, spectrum, rms, seed)
                        minus, best = oracle(rig, args.modes)
                        result["rows"][key] = {"case": case, "spectrum": spectrum, "rms_rad": rms,
                                               "seed": seed, "modes": args.modes,
                                               "minus_true": minus, "oracle": best,
                                               "rig": args.rig}
                        path.parent.mkdir(parents=True, exist_ok=True)
                        tmp = path.with_suffix(".tmp")
                        tmp.write_text(json.dumps(result, indent=1) + "\n")
                        os.replace(tmp, path)
                    rows = [r for r in result["rows"].values()
                            if (r["case"], r["spectrum"], r["rms_rad"], r["modes"],
                                r.get("rig")) == (case, spectrum, rms, args.modes, args.rig)]
                    o = np.array([r["oracle"] for r in rows])
                    mt = np.array([r["minus_true"] for r in rows])
                    print(f"{case} {spectrum} {rms:g} rad, Z4-Z{args.modes} (n = {len(rows)}): "
                          f"negated layer {np.median(mt):.3f}, ceiling {np.median(o):.3f} "
                          f"(min {o.min():.3f})  [{time.perf_counter() - t0:.0f} s]", flush=True)
    finally:
        rig.mic.close()
    result["machine"] = f"{os.cpu_count()} CPUs"
    result["date"] = time.strftime("%Y-%m-%d")
    path.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
