#!/usr/bin/env bash
# The GPU path of issue 29 item 4 in one call: the forward model, the networks, the refinement
# and one on-the-fly training epoch on a CUDA device, each figure beside the CPU ones of
# docs/benchmarks.md.
#
#   bash benchmarks/gpu.sh [OUT_DIR]                       # on a machine with CUDA
#   DEVICE=cpu QUICK=1 bash benchmarks/gpu.sh /tmp/gpu-dry  # the same steps, small, on a CPU
#
# Needs only numpy, torch, tqdm, typing_extensions and this tree (PYTHONPATH=src): no
# pymmcore-plus, napari or zarr, since the training renders its stacks on the fly. Writes at
# most seven files to OUT_DIR (default $OUT, else benchmarks/results/gpu): summary.txt,
# forward.json (recipe scale 0.25, N = 128 / 256), forward-full.json (full strength, N = 384 /
# 512), network.json, refine.json, train.log, history.json. About 5 minutes on an H100; every
# step runs even if one before it failed, and the exit status says whether all passed.
set -uo pipefail
out="${1:-${OUT:-benchmarks/results/gpu}}"
device="${DEVICE:-cuda}"
mkdir -p "$out"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
if [ "${QUICK:-0}" = 1 ]; then
    sizes="128"; full="384"; secs=1; steps=2; repeats=1; tsteps=2; tval=16
else
    sizes="128 256"; full="384 512"; secs=5; steps=20; repeats=5; tsteps=50; tval=256
fi
failed=0
step() {  # step NAME COMMAND...: run, log to summary.txt, remember a failure
    echo "== $1" | tee -a "$out/summary.txt"
    shift
    "$@" 2>&1 | tee -a "$out/summary.txt"
    local rc=${PIPESTATUS[0]}
    [ "$rc" = 0 ] || { echo "   (exit $rc)" | tee -a "$out/summary.txt"; failed=1; }
}
: > "$out/summary.txt"
step "device" python -c "
import platform, torch
d = torch.device('$device')
name = torch.cuda.get_device_name(d) if d.type == 'cuda' else platform.machine()
print(f'{d}: {name}; torch {torch.__version__}; python {platform.python_version()}')"
step "forward model, recipe scale 0.25" python benchmarks/bench_forward.py --backends torch \
    --device "$device" --configs realistic --sizes $sizes --seconds $secs --no-yardstick \
    --json "$out/forward.json"
step "forward model, full strength" python benchmarks/bench_forward.py --backends torch \
    --device "$device" --configs realistic --sizes $full --seconds $secs --scale 1 \
    --no-yardstick --json "$out/forward-full.json"
step "networks: training and inference steps" python benchmarks/bench_network.py \
    --device "$device" --steps $steps --json "$out/network.json"
step "refinement" python benchmarks/bench_refine.py --device "$device" --repeats $repeats \
    --json "$out/refine.json"
run="$(mktemp -d)"
step "one training epoch of network3-full's data, on the fly (N = 384, scale 1)" \
    python -m napari_reflao.cli train --preset network3 --on-the-fly --scale 1 \
    --pupil-size 384 --epochs 1 --steps-per-epoch $tsteps --val-size $tval --seed 41 \
    --device "$device" --out "$run/train"
grep -E "samples/s|MAE" "$out/summary.txt" | tail -3 > "$out/train.log"
cp "$run/train/history.json" "$out/history.json" 2>/dev/null || failed=1
rm -rf "$run"
echo "== done: $([ $failed = 0 ] && echo every step passed || echo a step failed, see above)" \
    | tee -a "$out/summary.txt"
exit $failed
