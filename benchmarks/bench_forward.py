"""Throughput of focus-stack generation: (3, 192, 192) uint8 stacks from 28 + 28 recipe coeffs.

Usage::

    python benchmarks/bench_forward.py [--sizes 128 256] [--batch 64] [--seconds 10]
                                       [--backends numpy torch] [--device cuda]
                                       [--no-yardstick] [--json results.json]

For each pupil size N and backend, two configurations are timed:

- ``reference``: the ideal instrument, no camera noise (the plain matrix/FFT pipeline);
- ``realistic``: ``Imperfections.typical()`` (mis-registered halves, off-conjugate excitation
  SLM) and camera noise — what dataset generation uses by default.

Coefficients are the paper's recipe at ``scale`` 0.25 (``draw_modulations('independent')``),
drawn once per batch outside the timed region. Prints a table and optionally writes JSON with
the machine, the date and each figure in samples per second.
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
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }


def bench(n: int, backend: str, config: str, batch: int, seconds: float, scale: float,
          device: str | None = None) -> dict:
    imp = Imperfections.none() if config == "reference" else Imperfections.typical()
    cam = CameraModel.noiseless() if config == "reference" else CameraModel()
    precision = "single"
    model = ForwardModel(OpticalParams(pupil_size_px=n), imp, 28, backend=backend,
                         precision=precision, device=device if backend == "torch" else None)
    rng = np.random.default_rng(0)
    start = 0
    mods = draw_modulations("independent", 0, start, batch, n_modes=28, scale=scale)
    model.stacks(mods[:, 0], mods[:, 1], camera=cam, rng=rng)  # warm-up: constants, caches
    done, elapsed, batches = 0, 0.0, 0
    while elapsed < seconds or batches < 3:
        start += batch
        mods = draw_modulations("independent", 0, start, batch, n_modes=28, scale=scale)
        t = time.perf_counter()
        out = model.stacks(mods[:, 0], mods[:, 1], camera=cam, rng=rng)
        elapsed += time.perf_counter() - t
        done += batch
        batches += 1
    shape = tuple(out.shape)
    return {
        "pupil_size_px": n,
        "backend": backend,
        "device": str(model.xp.device) if backend == "torch" else "cpu",
        "config": config,
        "batch": batch,
        "scale": scale,
        "samples": done,
        "seconds": elapsed,
        "samples_per_s": done / elapsed,
        "output_shape": list(shape[1:]),
    }


def plain_baseline(n: int, batch: int, seconds: float, scale: float) -> dict:
    """The yardstick of issue 2: a plain batched numpy matrix-DFT, run on the same machine now.

    Phase from the basis, ``exp(i phi)`` in the pupil, a mirror flip, three defocused planes by
    two complex64 matrix products each, ``|E|^2``, 8 bits. No imperfections, no noise.
    """
    from napari_reflao.optics import focal_coordinates, zernike_basis

    m = 192
    basis = zernike_basis(28, n).reshape(28, -1).astype(np.float32)
    r = focal_coordinates(n, 2.0 / n)
    u = focal_coordinates(m, 0.25)
    z4 = zernike_basis(4, n)[3]
    d = np.exp(-2j * np.pi * np.outer(u, r)).astype(np.complex64)
    defocus = [np.exp(1j * k * z4).astype(np.complex64) for k in (-2.0, 0.0, 2.0)]
    disk = (zernike_basis(1, n)[0] > 0).astype(np.float32)

    def run(mods: np.ndarray) -> np.ndarray:
        phi_e = (mods[:, 0].astype(np.float32) @ basis).reshape(-1, n, n)
        phi_d = (mods[:, 1].astype(np.float32) @ basis).reshape(-1, n, n)
        pupil = disk * np.exp(1j * (phi_e[:, ::-1, ::-1] + phi_d)).astype(np.complex64)
        out = np.empty((len(mods), 3, m, m), np.uint8)
        for k, f in enumerate(defocus):
            e = d @ (pupil * f) @ d.T
            i = e.real**2 + e.imag**2
            i *= 240 / i.max(axis=(-2, -1), keepdims=True)
            out[:, k] = np.rint(i).astype(np.uint8)
        return out

    start, done, elapsed = 0, 0, 0.0
    run(draw_modulations("independent", 0, 0, batch, n_modes=28, scale=scale))
    while elapsed < seconds or done < 3 * batch:
        start += batch
        mods = draw_modulations("independent", 0, start, batch, n_modes=28, scale=scale)
        t = time.perf_counter()
        run(mods)
        elapsed += time.perf_counter() - t
        done += batch
    return {"pupil_size_px": n, "backend": "plain numpy matrix DFT", "config": "yardstick",
            "batch": batch, "scale": scale, "samples": done, "seconds": elapsed,
            "samples_per_s": done / elapsed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--backends", nargs="+", default=["numpy", "torch"])
    ap.add_argument("--configs", nargs="+", default=["reference", "realistic"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--device", default=None,
                    help="the torch backend's device (default: torch's choice, e.g. cuda)")
    ap.add_argument("--no-yardstick", action="store_true",
                    help="skip the plain numpy matrix-DFT baseline (a CPU figure)")
    ap.add_argument("--json", default=None, help="write results here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    results = []
    for n in args.sizes:
        if not args.no_yardstick:
            r = plain_baseline(n, args.batch, args.seconds, args.scale)
            results.append(r)
            print(f"N={n:4d} plain numpy matrix DFT (yardstick) {r['samples_per_s']:8.1f} "
                  "samples/s", flush=True)
        for backend in args.backends:
            for config in args.configs:
                r = bench(n, backend, config, args.batch, args.seconds, args.scale, args.device)
                results.append(r)
                print(f"N={n:4d} {backend:6s} {r['device']:6s} {config:10s} "
                      f"{r['samples_per_s']:8.1f} samples/s", flush=True)
    report = {
        "benchmark": "forward",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "results": results,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
