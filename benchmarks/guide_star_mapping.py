"""Which excitation correction follows from a detection-path estimate, per reflector?

For a sample aberration ``s`` (an aberrating layer 0.5 mm above the reflector, the paper's
recipe at ``--scale``), compare the excitation Strehl ratio after correcting with the two
guide-star mappings of ``napari_reflao.correction.excitation_from_detection``:

- ``point``: identity (no pupil inversion),
- ``matrix``: the calibrated correspondence matrix ``M = diag((-1)^m)`` (``e = M^-1 d``),
- ``mirror``: the even part of ``d`` halved (odd modes unobservable),

given the ideal detection-path estimate ``d`` for each reflector (what a perfect Network 3 would
report, read off the pupil model): for a point scatterer the return pass only, ``d = s``; for a
mirror-like reflector (a mirror, or the focus on the surface of a silver-coated 9 um sphere),
the return field carries the inverted excitation pass too, ``d = (-1)^m s + s``.

Usage: ``python benchmarks/guide_star_mapping.py [--seeds 20] [--scale 0.25] [--json F]``
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from napari_reflao.correction import excitation_from_detection
from napari_reflao.datasets import recipe_coefficients
from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample, parity_vector
from napari_reflao.optics.metrics import excitation_strehl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    j = 28
    # N = 256: the mirror-like estimate doubles the even modes (steeper than N = 128 samples)
    model = ForwardModel(OpticalParams(pupil_size_px=256), Imperfections.none(), j)
    par = parity_vector(j)
    m = np.diag(par)
    mappings = ("point", "matrix", "mirror")
    rows = {f"{r}/{mp}": [] for r in ("point", "mirror-like") for mp in mappings}
    before = []
    for seed in range(args.seeds):
        s = recipe_coefficients(np.random.default_rng(seed), n_modes=j, scale=args.scale)
        sample = Sample(layer_rad=s, layer_distance_um=500.0)
        before.append(float(excitation_strehl(model, np.zeros(j), sample)))
        for reflector, d in (("point", s), ("mirror-like", par * s + s)):
            for mapping in mappings:
                e = excitation_from_detection(d, mapping, m)
                rows[f"{reflector}/{mapping}"].append(
                    float(excitation_strehl(model, -e, sample))
                )
    out = {
        "scale": args.scale,
        "seeds": args.seeds,
        "median_strehl_before": float(np.median(before)),
        "median_strehl_after": {k: float(np.median(v)) for k, v in rows.items()},
    }
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
