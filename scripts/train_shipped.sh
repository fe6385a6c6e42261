#!/usr/bin/env bash
# Train the shipped default models (network2: mirror, coupled; network3: guide star, detection
# only) on simulator data: the same chain of runs that made the shipped files, stage by stage.
# Every stage resumes from its checkpoint (written every 200 steps) and a finished stage is
# skipped, so this one command can span several working sessions: run it again to continue.
#
#   bash scripts/train_shipped.sh                         # all stages, both models
#   REFLAO_DATA=/big/disk bash scripts/train_shipped.sh   # where stores and runs go
#   REFLAO_MODELS="network3" bash scripts/train_shipped.sh
#   REFLAO_DRY_RUN=1 bash scripts/train_shipped.sh        # print the commands only
#
# Stores (recipe scale 0.25, typical rig imperfections, camera noise, J = 28): training stores
# from seeds 11-15, held-out stores of 2 000 samples from seeds 111 / 112 (never trained on).
# Stages: the paper CNN from scratch, then fine-tuning runs, each starting from the previous
# stage's best model (--init), with a lower learning rate and, for network3, fresh data. The
# per-stage numbers (epochs, rates, seeds) are those of the runs recorded in the shipped
# model.json (training.init... chain); docs/networks.md explains the choices. Deviation: stage
# nw3-ft4 ran its first epoch in float32 and the rest in bfloat16; here it is bfloat16 from the
# start. Drop --precision bfloat16 on a CPU without AVX-512 BF16 / AMX (it is slower there).
# After the last stage: the model is stored into src/napari_reflao/models/<name>/ with float16
# weights (scripts/ship_model.py), then the held-out evaluation and the figure.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${REFLAO_DATA:-$HOME/reflao-data}"
MODELS="${REFLAO_MODELS:-network2 network3}"
DRY="${REFLAO_DRY_RUN:-0}"
mkdir -p "$DATA" docs/images

run() { echo "+ $*" >&2; if [ "$DRY" != 1 ]; then "$@"; fi; }

store() {  # store KIND SEED N NAME
  run reflao simulate --kind "$1" -n "$3" --scale 0.25 --seed "$2" --out "$DATA/$4.zarr" \
      --resume --json
}

stage() {  # stage PRESET RUN STORE INIT EPOCHS LR DECAY DECAY_START PATIENCE SEED VAL [EXTRA...]
  local preset=$1 out=$2 data=$3 init=$4 epochs=$5 lr=$6 decay=$7 start=$8 patience=$9
  local seed=${10} val=${11}
  shift 11
  local args=()
  if [ "$init" != - ]; then args+=(--init "$DATA/$init/model"); fi
  if [ -f "$DATA/$out/checkpoint.safetensors" ]; then args+=(--resume); fi
  run reflao train --preset "$preset" --data "$DATA/$data.zarr" --epochs "$epochs" --lr "$lr" \
      --lr-decay "$decay" --lr-decay-start "$start" --min-lr 1e-5 --patience "$patience" \
      --seed "$seed" --val-fraction "$val" --checkpoint-every 200 --out "$DATA/$out" \
      "${args[@]}" "$@" --json
}

ship() {  # ship NAME RUN KIND
  local name=$1 out=$2 kind=$3
  # float16 weights, replacing the predecessor (docs/networks.md, "Committing a model file");
  # its variance head is then stale: `reflao train-uncertainty --attach` trains a new one
  run python scripts/ship_model.py "$DATA/$out/model" "src/napari_reflao/models/$name" \
      --data "$DATA/$kind-test.zarr"
  local report="docs/evaluation-$name.json"
  [ "$DRY" = 1 ] && report=/dev/null
  run reflao evaluate --model "src/napari_reflao/models/$name" --data "$DATA/$kind-test.zarr" \
      --figure "docs/images/evaluation-$name.png" --json > "$report"
}

for name in $MODELS; do
  case $name in
    network2)
      store coupled 12 40000 coupled-train
      store coupled 112 2000 coupled-test
      #     preset   run       store         init      ep  lr     decay start pat seed val
      stage network2 nw2-0     coupled-train -         5   3e-4   0.75  4     4   0    0.1
      stage network2 nw2-ft1   coupled-train nw2-0     10  2e-4   0.8   0     3   0    0.1
      ship network2 nw2-ft1 coupled
      ;;
    network3)
      store detection 11 40000 detection-train
      store detection 13 100000 detection-train2
      store detection 14 100000 detection-train3
      store detection 15 200000 detection-train4
      store detection 111 2000 detection-test
      stage network3 nw3-0     detection-train  -        6   3e-4   0.75  4     4   0    0.1
      stage network3 nw3-ft1   detection-train  nw3-0    10  2e-4   0.8   0     3   0    0.1
      stage network3 nw3-ft2   detection-train  nw3-ft1  5   1.2e-4 0.88  0     3   1    0.1
      stage network3 nw3-ft3   detection-train2 nw3-ft2  6   8e-5   0.8   0     3   2    0.03
      stage network3 nw3-ft4   detection-train3 nw3-ft3  4   3e-5   0.85  0     3   3    0.03 \
          --precision bfloat16
      stage network3 nw3-ft5   detection-train4 nw3-ft4  6   4e-5   0.75  0     3   4    0.015 \
          --precision bfloat16 --ema 0.999
      ship network3 nw3-ft5 detection
      ;;
    *) echo "unknown model $name (network2, network3)" >&2; exit 2 ;;
  esac
done
