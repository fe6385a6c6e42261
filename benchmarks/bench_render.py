"""Dataset rendering at the paper's full strength: samples/s of `reflao simulate`'s render path.

Usage::

    python benchmarks/bench_render.py [--kind coupled] [--pupil-size 512] [-n 256]
                                      [--scale 1] [--transforms fast|before] [--json out.json]

Renders ``n`` focus stacks (3 x 192 x 192 uint8, camera noise on, typical imperfections, a
mirror at focus) the way the direct backend of ``reflao simulate`` does: two threads, one
single-precision :class:`~napari_reflao.optics.ForwardModel` each, chunks of 128 samples in
batches of 64, every sample's noise from ``noise_rng(seed, index)``. One chunk is rendered
first to make the models' constants and is not counted. Nothing is written to disk: this is the
render alone (``reflao simulate`` adds the store's writes, on a background thread).

``--transforms before`` switches the numpy transforms back to those used before issue 29
(``ForwardModel.fast_transforms = False``: pruned FFT cameras, matrix Fresnel propagation); on
a tree without that switch it is what the tree does anyway. The scale-1 recipe needs
``--pupil-size 384`` (detection) or ``512`` (coupled, independent) to pass the phase-step check.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import numpy as np

from napari_reflao.datasets import draw_modulations
from napari_reflao.datasets._render import _render_chunk, _render_models
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams, Sample


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (or ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def bench(kind: str, pupil_size_px: int, n: int, scale: float, seed: int, transforms: str,
          chunk: int = 128, batch: int = 64) -> dict:
    """Render ``n`` samples (after one uncounted chunk); the figures in samples per second."""
    params = OpticalParams(pupil_size_px=pupil_size_px)

    def make() -> ForwardModel:
        return ForwardModel(params, Imperfections.typical(), 28, precision="single")

    models = _render_models(make)
    if transforms == "before":
        for m in models:
            m.fast_transforms = False  # an attribute the earlier tree lacks and ignores
    camera, sample = CameraModel(), Sample()

    def render(lo: int, count: int) -> np.ndarray:
        coeffs = draw_modulations(kind, seed, lo, count, 28, scale).astype(np.float32)
        return _render_chunk(models, coeffs, lo, seed, batch, camera, sample)

    t = time.perf_counter()
    render(0, chunk)  # constants, caches, buffers
    warm_s = time.perf_counter() - t
    done, elapsed = 0, 0.0
    while done < n:
        count = min(chunk, n - done)
        t = time.perf_counter()
        images = render(chunk + done, count)
        elapsed += time.perf_counter() - t
        done += count
    return {
        "kind": kind,
        "pupil_size_px": pupil_size_px,
        "scale": scale,
        "seed": seed,
        "transforms": transforms,
        "samples": done,
        "image_shape": list(images.shape[1:]),
        "seconds": round(elapsed, 3),
        "warm_up_seconds": round(warm_s, 3),
        "samples_per_s": round(done / elapsed, 2),
    }


def main() -> None:
    """Parse the arguments, render, print one line (and write JSON with ``--json``)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kind", default="coupled", choices=["independent", "coupled", "detection"])
    ap.add_argument("--pupil-size", type=int, default=512)
    ap.add_argument("-n", "--n-samples", type=int, default=256)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=None,
                    help="dataset seed (default that of the held-out store of docs/networks.md: "
                         "211 for detection, 212 otherwise)")
    ap.add_argument("--transforms", default="fast", choices=["fast", "before"])
    ap.add_argument("--json", default=None, help="write the result here")
    args = ap.parse_args()
    seed = args.seed if args.seed is not None else (211 if args.kind == "detection" else 212)
    result = bench(args.kind, args.pupil_size, args.n_samples, args.scale, seed, args.transforms)
    result.update(cpu=cpu_model(), cores=os.cpu_count(), numpy=np.__version__,
                  date=datetime.date.today().isoformat())
    print(f"{result['kind']} N={result['pupil_size_px']} scale {result['scale']} "
          f"({result['transforms']}): {result['samples_per_s']} samples/s "
          f"({result['samples']} in {result['seconds']} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
