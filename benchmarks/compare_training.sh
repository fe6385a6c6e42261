#!/usr/bin/env bash
# Same data, same budget: the paper CNN vs the ResNet on a store, and the paper CNN trained on
# the fly (no store). network3 preset (guide star, detection only), 4 epochs x 100 steps x 64
# samples = 25 600 training samples each, Adam 3e-4, seed 0; each model is then evaluated on
# the same independent held-out store. Results: benchmarks/results/compare_training.json.
#
#   DATA=~/reflao-data bash benchmarks/compare_training.sh
# needs $DATA/detection-train.zarr and $DATA/detection-test.zarr (scripts/train_shipped.sh
# makes both; `reflao simulate --kind detection -n 40000 --scale 0.25 --seed 11` and
# `-n 2000 --seed 111`). Each run resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${DATA:-$HOME/reflao-data}"
OUT="${OUT:-$DATA/compare}"
common=(--preset network3 --epochs 4 --steps-per-epoch 100 --lr 3e-4 --patience 0 --seed 0
        --checkpoint-every 50 --json)
mkdir -p "$OUT" benchmarks/results
run() {  # name, then reflao train arguments
  local name=$1; shift
  local resume=(); [ -f "$OUT/$name/checkpoint.safetensors" ] && resume=(--resume)
  local t0; t0=$(date +%s)
  reflao train "${common[@]}" "$@" --out "$OUT/$name" "${resume[@]}" > "$OUT/$name.train.json"
  echo $(( $(date +%s) - t0 )) > "$OUT/$name.wall_s"
  reflao evaluate --model "$OUT/$name/model" --data "$DATA/detection-test.zarr" --json \
      > "$OUT/$name.eval.json"
}
run paper-store --data "$DATA/detection-train.zarr"
run resnet-store --arch resnet --data "$DATA/detection-train.zarr"
run paper-on-the-fly --on-the-fly --val-size 1024
python - "$OUT" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1]); rows = {}
for name in ("paper-store", "resnet-store", "paper-on-the-fly"):
    ev = json.loads((out / f"{name}.eval.json").read_text())
    tr = json.loads((out / f"{name}.train.json").read_text())
    rows[name] = {
        "mae_det": ev["mae_det"], "random_pairing_mae_det": ev["random_pairing_mae_det"],
        "ratio": ev["mae_det"] / ev["random_pairing_mae_det"],
        "mae_even_det": ev["mae_even_det"], "mae_odd_det": ev["mae_odd_det"],
        "best_val_mae_rad": tr["best_val_mae_rad"], "global_step": tr["global_step"],
        "wall_s": int((out / f"{name}.wall_s").read_text()),
    }
text = json.dumps(rows, indent=1)
pathlib.Path("benchmarks/results/compare_training.json").write_text(text + "\n")
print(text)
PY
