#!/usr/bin/env bash
# Train the shipped default models (network2: mirror, coupled; network3: guide star, detection
# only) on simulator data, from scratch or resuming wherever an earlier run stopped. Every step
# checkpoints, so this one command can span several working sessions; run it again to continue.
#
#   bash scripts/train_shipped.sh            # all steps
#   REFLAO_DATA=/big/disk bash scripts/train_shipped.sh
#
# Steps (each resumes), network2 first: 40 000-sample training stores per kind (recipe scale
# 0.25, typical rig imperfections, camera noise); training (paper CNN, MAE, Adam at 3e-4 for
# epochs 0-4, then x0.75 per epoch down to 1e-5, early stop after 4 epochs without improvement,
# at most REFLAO_EPOCHS epochs); an independent held-out store of 2 000 samples per kind;
# evaluation; and copying the best model into src/napari_reflao/models/<name>/.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${REFLAO_DATA:-$HOME/reflao-data}"
N_TRAIN="${REFLAO_N_TRAIN:-40000}"
EPOCHS="${REFLAO_EPOCHS:-30}"
mkdir -p "$DATA" docs/images

run() { echo "+ $*" >&2; "$@"; }

for spec in "network2 coupled 12" "network3 detection 11"; do
  set -- $spec
  name=$1 kind=$2 seed=$3
  run reflao simulate --kind "$kind" -n "$N_TRAIN" --scale 0.25 --seed "$seed" \
      --out "$DATA/$kind-train.zarr" --resume --json
  run reflao simulate --kind "$kind" -n 2000 --scale 0.25 --seed "$((seed + 100))" \
      --out "$DATA/$kind-test.zarr" --resume --json
  resume=()
  [ -f "$DATA/train-$name/checkpoint.safetensors" ] && resume=(--resume)
  run reflao train --preset "$name" --data "$DATA/$kind-train.zarr" --epochs "$EPOCHS" \
      --lr 3e-4 --lr-decay 0.75 --lr-decay-start 4 --min-lr 1e-5 --patience 4 \
      --checkpoint-every 200 --seed 0 \
      --out "$DATA/train-$name" "${resume[@]}" --json
  mkdir -p "src/napari_reflao/models/$name"
  cp "$DATA/train-$name/model/model.safetensors" "$DATA/train-$name/model/model.json" \
     "src/napari_reflao/models/$name/"
  run reflao evaluate --model "src/napari_reflao/models/$name" --data "$DATA/$kind-test.zarr" \
      --figure "docs/images/evaluation-$name.png" --json > "docs/evaluation-$name.json"
done
