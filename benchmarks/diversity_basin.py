"""Why the mirror's diversity fit fails at 2.2 rad: its basin and Gonsalves' gamma (issue 25).

Usage::

    python benchmarks/diversity_basin.py [--spectra recipe concentrated] [--rms 2.2]
        [--first-seed 9001] [--n 8] [--json benchmarks/results/diversity-basin.json]

For each sample of ``bench_robustness.py`` (beads on a mirror, the layer 0.5 mm above them;
the same config, seeds and properties), the default correction (``hybrid_correct``, search
``auto``, network2 refined) runs unchanged, and every phase-diversity fit it makes
(:meth:`DiversityFitter.fit <napari_reflao.correction.DiversityFitter.fit>`) is repeated on the
same frames from the **layer's own coefficients** (the truth, as a pupil phase: what the fit
would find if its basin held it), under two noise-to-object ratios ``gamma`` of Gonsalves'
metric: the one the fit uses (estimated at its start, :meth:`DiversityFitter._gamma`) and the one
estimated at the layer. Per fit it records each end's cost and its distance from the layer
(rad RMS over Z4..ZJ). No frame is added: the search sees only its own fits.

What it answers: where a fit ends far from the layer, is that because the frames do not pin the
phase down (the fit from the layer ends as high as the fit from the start, or drifts away), or
because the fit's start lies outside the basin of a lower minimum near the layer (an
optimisation failure, which a better optimiser would mend)? Resumable: a re-run skips the
samples the JSON holds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
METHOD = "hybrid_curvature_diversity+refine"  # the mirror's default, auto (bench_robustness)
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "diversity-basin.json"


def _distance(a: np.ndarray, layer: np.ndarray) -> float:
    """RMS (rad) of ``a - layer`` over Z4..ZJ."""
    return float(np.sqrt(np.sum((a[3:] - layer[3:]) ** 2)))


def instrument(records: list[dict], rig) -> None:
    """Wrap ``DiversityFitter.fit`` so that every fit is repeated from the layer (see above)."""
    import napari_reflao.correction._diversity as div

    plain = div.DiversityFitter.fit
    if getattr(plain, "_basin", False):
        return

    def fit(self, frames, exc_slm_rad, *, start_rad=None, dark_counts_per_px=0.0, modes=None):
        got = plain(self, frames, exc_slm_rad, start_rad=start_rad,
                    dark_counts_per_px=dark_counts_per_px, modes=modes)
        layer = np.zeros(self.n_modes)
        sample = rig.bench.sample  # the truth, as the bench holds it
        lay = np.asarray(sample.layer_rad if sample.layer_rad is not None else sample.exc_rad,
                         dtype=float)[: self.n_modes]
        layer[: lay.size] = lay
        layer[:3] = 0.0
        kw = {"dark_counts_per_px": dark_counts_per_px, "modes": modes}
        saved = self.gamma
        try:
            self.gamma = got.gamma  # the start's gamma, from the layer
            from_layer = plain(self, frames, exc_slm_rad, start_rad=layer, **kw)
            self.gamma = None  # gamma estimated at the layer
            layer_gamma = plain(self, frames, exc_slm_rad, start_rad=layer, **kw)
            self.gamma = layer_gamma.gamma  # the layer's gamma, from the fit's start
            start_lg = plain(self, frames, exc_slm_rad, start_rad=got.start_rad, **kw)
        finally:
            self.gamma = saved
        records.append({
            "frames": got.frames,
            "mean_counts_per_px": float(np.mean(frames)),
            "start_distance_rad": _distance(got.start_rad, layer),
            "gamma_start": got.gamma, "gamma_layer": layer_gamma.gamma,
            "start_gamma": {"from_start": [got.cost, _distance(got.exc_rad, layer)],
                            "from_layer": [from_layer.cost, _distance(from_layer.exc_rad, layer)]},
            "layer_gamma": {"from_start": [start_lg.cost, _distance(start_lg.exc_rad, layer)],
                            "from_layer": [layer_gamma.cost,
                                           _distance(layer_gamma.exc_rad, layer)]},
        })
        return got

    fit._basin = True  # type: ignore[attr-defined]
    div.DiversityFitter.fit = fit


def summarise(rows: dict) -> dict:
    """Per gamma: how often the fit from the layer ends lower than the fit from the start, and
    both ends' median distance from the layer (rad RMS), over every fit of every sample."""
    fits = [f for r in rows.values() for f in r["fits"]]
    out: dict = {"fits": len(fits), "samples": len(rows)}
    if not fits:
        return out
    out["gamma_start_over_layer_median"] = float(np.median(
        [f["gamma_start"] / f["gamma_layer"] for f in fits]))
    for g in ("start_gamma", "layer_gamma"):
        s = np.array([f[g]["from_start"] for f in fits])
        t = np.array([f[g]["from_layer"] for f in fits])
        out[g] = {"layer_lower": float(np.mean(t[:, 0] < s[:, 0])),
                  "distance_from_start_median": float(np.median(s[:, 1])),
                  "distance_from_layer_median": float(np.median(t[:, 1]))}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--spectra", nargs="+", default=["recipe", "concentrated"])
    p.add_argument("--rms", type=float, nargs="+", default=[2.2])
    p.add_argument("--first-seed", type=int, default=9001)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--json", default=str(DEFAULT_JSON))
    args = p.parse_args()

    import torch
    from bench_robustness import Rig, _key, _load, _save, run_sample

    from napari_reflao.correction import Corrector

    torch.set_num_threads(args.threads)
    path = Path(args.json)
    result = _load(path)
    rig = Rig(args.config)
    result["machine"] = (f"{platform.node()} {platform.processor() or platform.machine()}, "
                         f"{os.cpu_count()} CPUs")
    result["date"] = time.strftime("%Y-%m-%d")
    records: list[dict] = []
    instrument(records, rig)
    try:
        corrector = Corrector.from_model(rig.mic, "network2", mode="mirror")
        for spectrum in args.spectra:
            for rms in args.rms:
                for seed in range(args.first_seed, args.first_seed + args.n):
                    key = _key("layer", spectrum, rms, seed)
                    if key in result["rows"]:
                        continue
                    records.clear()
                    row = run_sample(rig, corrector, None, [METHOD],
                                     ("layer", spectrum, rms, seed))
                    before, after = row["two_photon_before"], row[METHOD]["two_photon_after"]
                    result["rows"][key] = {"two_photon_before": before,
                                           "two_photon_after": after, "fits": list(records)}
                    _save(path, result)
                    print(f"{key}: {before:.3f} -> {after:.3f}, "
                          f"{len(records)} fits", flush=True)
    finally:
        rig.mic.close()
    result["summary"] = summarise(result["rows"])
    _save(path, result)
    print(json.dumps(result["summary"], indent=1))


if __name__ == "__main__":
    main()
