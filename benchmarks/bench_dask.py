"""Dataset generation on Dask workers against one process (issue 29 item 1): samples/s.

Usage::

    python benchmarks/bench_dask.py [--samples 1024] [--chunk-size 128] [--workers 1 2]
                                    [--pupil-size 128] [--camera-size 192] [--repeats 1]
                                    [--json benchmarks/results/dask.json]

Each configuration writes the same store (``independent``, the default optics and noise, seed
0) into a fresh temporary directory: first serially (``scheduler=None``, the chunk split between
two threads as always), then on a ``LocalCluster`` of N worker processes of one thread each
(each task renders its chunk on two threads of its own, as serially), for every N of
``--workers``. The cluster is started before the clock starts (a Slurm or Kubernetes cluster
is also running before the run). Every Dask store is checked to be byte-identical to the
serial one. Reports wall time, samples/s and the speed-up over serial; with ``--repeats`` the
configurations run in turn that many times and the best of each is kept.

On a shared machine these are lower bounds; the load average at the start and end of each run
is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path


def _files(path: Path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes()
            for array in ("images", "coefficients")
            for f in sorted((path / array).rglob("*")) if f.is_file()}


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--chunk-size", type=int, default=128)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--pupil-size", type=int, default=128)
    p.add_argument("--camera-size", type=int, default=192)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import distributed

    from napari_reflao.datasets import generate_dataset
    from napari_reflao.optics import OpticalParams

    kw = {"kind": "independent", "n_samples": args.samples, "chunk_size": args.chunk_size,
          "seed": 0, "params": OpticalParams(pupil_size_px=args.pupil_size,
                                             camera_size_px=args.camera_size)}
    root = Path(tempfile.mkdtemp(prefix="bench-dask-"))
    best: dict[str, dict] = {}
    try:
        clusters = {n: distributed.LocalCluster(n_workers=n, threads_per_worker=1,
                                                processes=True, dashboard_address=":0",
                                                silence_logs=50)
                    for n in args.workers}
        clients = {n: distributed.Client(c) for n, c in clusters.items()}
        serial_store = root / "serial.zarr"
        for r in range(args.repeats):
            for name in ["serial", *(f"dask-{n}" for n in args.workers)]:
                path = root / f"{name}.zarr"
                shutil.rmtree(path, ignore_errors=True)
                shutil.rmtree(root / f".{name}.zarr.lock", ignore_errors=True)
                scheduler = None if name == "serial" else clients[int(name.split("-")[1])]
                load0 = os.getloadavg()[0]
                t = time.perf_counter()
                report = generate_dataset(path, scheduler=scheduler, **kw)
                wall = time.perf_counter() - t
                row = {"config": name, "repeat": r, "wall_s": round(wall, 2),
                       "samples_per_s": round(args.samples / wall, 1),
                       "render_wait_s": round(report.render_s, 2),
                       "write_s": round(report.write_s, 2),
                       "load_avg_start": round(load0, 2),
                       "load_avg_end": round(os.getloadavg()[0], 2)}
                if name != "serial":
                    row["byte_identical"] = _files(path) == _files(serial_store)
                print(json.dumps(row), flush=True)
                if name not in best or wall < best[name]["wall_s"]:
                    best[name] = row
        for c in clients.values():
            c.close()
        for c in clusters.values():
            c.close()
    finally:
        shutil.rmtree(root, ignore_errors=True)
    serial = best["serial"]["wall_s"]
    for row in best.values():
        row["speedup"] = round(serial / row["wall_s"], 2)
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{_cpu()}, {os.cpu_count()} cores",
        "samples": args.samples, "chunk_size": args.chunk_size,
        "pupil_size_px": args.pupil_size, "camera_size_px": args.camera_size,
        "best": list(best.values()),
    }
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
