#!/usr/bin/env bash
# Run every benchmark and write JSON results to benchmarks/results/ (see docs/benchmarks.md).
# Run on a quiet machine: the figures are throughputs of the 2 cores. FULL=1 adds the
# 180 000-sample dataset run.
set -euo pipefail
cd "$(dirname "$0")/.."
R=benchmarks/results
mkdir -p "$R"
python benchmarks/bench_forward.py --seconds "${SECONDS_PER_CASE:-8}" --json "$R/forward.json"
python benchmarks/bench_devices.py --stacks 200 --json "$R/devices.json"
python benchmarks/bench_network.py --steps 10 --json "$R/network.json"
tmp=$(mktemp -d)
reflao simulate --kind independent -n 4096 --out "$tmp/bench.zarr" --json > "$R/simulate.json"
reflao simulate --kind independent -n 1024 --backend devices --config mm_config/reflao_sim.cfg \
  --out "$tmp/devices.zarr" --json > "$R/simulate_devices.json"
python benchmarks/bench_correction.py --cases loop --json "$R/loop.json"
if [ "${FULL:-0}" = 1 ]; then  # the issue's 180 000-sample run (about 8 minutes, 5.8 GB)
  reflao simulate --kind independent -n 180000 --out "$tmp/big.zarr" --json > "$R/simulate_180k.json"
fi
reflao train --preset network1 --data "$tmp/bench.zarr" --epochs 1 --steps-per-epoch 40 \
  --val-fraction 0.05 --out "$tmp/train" --json > "$R/train_from_zarr.json"
rm -rf "$tmp"
