"""Speed of the networks on 3 x 192 x 192 inputs: training throughput and inference latency.

Usage::

    python benchmarks/bench_network.py [--arch paper resnet] [--threads 2] [--batch 64]
                                       [--steps 10] [--device cpu] [--json results.json]

For each architecture (network1 outputs, 2 x 28 coefficients):

- ``train_samples_per_s``: Adam steps (MAE loss) on batches of in-memory uint8 tensors,
  normalised on the fly, in the channels-last layout the trainer uses, after two warm-up steps;
- ``train_samples_per_s_bfloat16``: the same under bfloat16 autocast (``reflao train
  --precision bfloat16``; fast on CPUs with AVX-512 BF16 / AMX and on Ampere+ GPUs);
- ``infer_b1_median_ms``: median latency of ``predict`` on one stack (evaluation mode);
- ``infer_b64_samples_per_s``: ``predict`` throughput at batch 64.

On a shared machine these are lower bounds.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np
import torch

from napari_reflao.network import build_from_spec, count_parameters, predict, spec_for_preset
from napari_reflao.training import output_targets


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(arch: str, batch: int, steps: int, device: torch.device) -> dict:
    spec = spec_for_preset("network1", architecture=arch)
    torch.manual_seed(0)
    model = build_from_spec(spec).to(device, memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    x_u8 = torch.as_tensor(rng.integers(0, 256, (batch, 3, 192, 192), dtype=np.uint8)).to(device)
    c = torch.as_tensor(rng.normal(size=(batch, 2, 28)).astype(np.float32)).to(device)
    y = output_targets(c, spec)
    model.train()

    def step(bf16: bool) -> None:
        x = x_u8.float().mul_(1 / 255).contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = model(x)
        loss = (pred.float() - y).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    train_rate = {}
    for bf16 in (False, True):
        for _ in range(2):
            step(bf16)
        _sync(device)
        t = time.perf_counter()
        for _ in range(steps):
            step(bf16)
        _sync(device)
        train_rate[bf16] = steps * batch / (time.perf_counter() - t)

    model.eval()
    one = x_u8[:1].cpu().numpy()
    for _ in range(3):
        predict(model, spec, one)
    lat = []
    for _ in range(max(20, steps)):
        t = time.perf_counter()
        predict(model, spec, one)
        lat.append(time.perf_counter() - t)
    many = x_u8.cpu().numpy()
    predict(model, spec, many)
    t = time.perf_counter()
    reps = max(2, steps // 3)
    for _ in range(reps):
        predict(model, spec, many, batch_size=batch)
    infer_rate = reps * batch / (time.perf_counter() - t)
    return {
        "arch": arch,
        "parameters": count_parameters(model),
        "train_batch": batch,
        "train_samples_per_s": train_rate[False],
        "train_samples_per_s_bfloat16": train_rate[True],
        "infer_b1_median_ms": 1e3 * statistics.median(lat),
        "infer_b64_samples_per_s": infer_rate,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--arch", nargs="+", default=["paper", "resnet"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu()
    rows = [bench(a, args.batch, args.steps, device) for a in args.arch]
    print(f"{name}, torch {torch.__version__}, {args.threads} threads, batch {args.batch}")
    print(f"{'arch':8} {'params':>10} {'train/s':>9} {'bf16 /s':>9} {'b1 ms':>8} {'b64 /s':>9}")
    for r in rows:
        print(f"{r['arch']:8} {r['parameters']:>10} {r['train_samples_per_s']:9.1f} "
              f"{r['train_samples_per_s_bfloat16']:9.1f} "
              f"{r['infer_b1_median_ms']:8.2f} {r['infer_b64_samples_per_s']:9.1f}")
    if args.json:
        out = {"device": name, "torch": torch.__version__, "threads": args.threads,
               "date": time.strftime("%Y-%m-%d"), "results": rows}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
