"""Throughput of the simulated rig: ``display(exc, det)`` + ``snap_stack()`` through UniMMCore.

Usage::

    python benchmarks/bench_devices.py [--config mm_config/reflao_sim.cfg] [--stacks 200]
                                       [--settle-ms 10] [--scale 0.25] [--blas-threads 1]
                                       [--json results.json]

Default optics (N = 128, three 192 x 192 planes), the SLM's default 10 ms settle time (the
acquisition waits it out after every pattern, so it bounds the rate at 100 stacks/s), noise on.
Coefficients are the paper's recipe (``draw_modulations('independent')``), drawn before the
timed loop. Reports stacks per second of the plain ``display`` + ``snap_stack`` loop, the median
time of each step, and the rate of ``Microscope.acquire`` (same work, the next frame drawn in a
worker thread during the settle wait):

- ``frame``: coefficients -> 1152 x 1920 uint8 frame (pattern renderer);
- ``display``: ``setSLMImage`` + ``displaySLMImage`` (the bench renders the settled stack here,
  inside the settle window);
- ``settle``: the rest of the settle wait;
- ``snap``: the three cameras snapped in turn and cropped.

On a shared machine these are lower bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--stacks", type=int, default=200)
    p.add_argument("--settle-ms", type=float, default=None, help="default: the config's")
    p.add_argument("--scale", type=float, default=0.25)
    p.add_argument(
        "--blas-threads",
        type=int,
        default=None,
        help="OPENBLAS_NUM_THREADS for this run (set before numpy loads); 1 avoids the "
        "thread wake-ups that dominate small GEMMs on a busy machine",
    )
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.blas_threads is not None:
        os.environ["OPENBLAS_NUM_THREADS"] = str(args.blas_threads)
    from napari_reflao.acquisition import from_config
    from napari_reflao.datasets import draw_modulations

    scope = from_config(args.config)
    core = scope.core
    if args.settle_ms is not None:
        core.setProperty(scope.slm, "SettleTime_ms", args.settle_ms)
    coeffs = draw_modulations("independent", 0, 0, args.stacks + 1, scale=args.scale)
    scope.display(coeffs[0, 0], coeffs[0, 1])  # warm-up: renderer plans, forward model
    scope.snap_stack()

    steps: dict[str, list[float]] = {"frame": [], "display": [], "settle": [], "snap": []}
    t_start = time.perf_counter()
    for exc, det in coeffs[1:]:
        t0 = time.perf_counter()
        frame = scope.frame(exc, det)
        t1 = time.perf_counter()
        core.setSLMImage(scope.slm, frame)
        core.displaySLMImage(scope.slm)
        t2 = time.perf_counter()
        scope.wait_for_slm()
        t3 = time.perf_counter()
        scope.snap_stack()
        t4 = time.perf_counter()
        for key, dt in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            dt_ms = dt * 1e3
            steps[key].append(dt_ms)
    elapsed = time.perf_counter() - t_start
    t_pipe = time.perf_counter()
    n_pipe = sum(1 for _ in scope.acquire(coeffs[1:]))
    pipelined = n_pipe / (time.perf_counter() - t_pipe)
    result = {
        "machine": platform.node(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "config": args.config,
        "settle_ms": float(core.getProperty(scope.slm, "SettleTime_ms")),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "load_average": os.getloadavg()[0],
        "stacks": args.stacks,
        "stacks_per_s": args.stacks / elapsed,
        "acquire_stacks_per_s": pipelined,
        "median_ms": {k: statistics.median(v) for k, v in steps.items()},
    }
    print(
        f"{result['stacks_per_s']:.1f} stacks/s ({args.stacks} stacks, settle "
        f"{result['settle_ms']:g} ms)"
    )
    for k, v in result["median_ms"].items():
        print(f"  {k:8s} {v:6.2f} ms (median)")
    print(f"{pipelined:.1f} stacks/s with Microscope.acquire (next frame drawn while settling)")
    print(
        f"OPENBLAS_NUM_THREADS={result['openblas_num_threads']}, load average "
        f"{result['load_average']:.1f} on {os.cpu_count()} cores"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    scope.close()


if __name__ == "__main__":
    main()
