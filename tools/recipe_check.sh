#!/usr/bin/env bash
# Does configs/cpu-small.toml beat constant velocity? The acceptance procedure end to end:
# kraken synth 1,000 training scenes (10 files x 100) and 100 validation scenes with other seeds,
# make preprocess each, kraken train, kraken predict of best.pt and of the constant-velocity
# baseline, kraken eval of both against the validation TFRecords, then a comparison of the
# averaged minADE, minFDE, miss rate and mAP, overall and per type.
#
#   tools/recipe_check.sh                          # TRAIN_SEED=101 VAL_SEED=202 SEED=0 OUT=data/recipe
#   TRAIN_SEED=7 VAL_SEED=8 SEED=1 OUT=data/recipe-7 tools/recipe_check.sh
#   CONFIG=my.toml TAG=my SEED=2 tools/recipe_check.sh   # results in $OUT/run-my-seed2
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/recipe}
TRAIN_SEED=${TRAIN_SEED:-101}
VAL_SEED=${VAL_SEED:-202}
SEED=${SEED:-0}
CONFIG=${CONFIG:-configs/cpu-small.toml}
ETL="env CUDA_VISIBLE_DEVICES= .venv-etl/bin/python"
TRAIN=.venv-train/bin/python
[[ -f $OUT/raw-train/training.tfrecord-00009-of-00010 ]] || \
  $ETL -m kraken synth --out "$OUT/raw-train" --files 10 --scenes-per-file 100 --seed "$TRAIN_SEED" --split training --workers 1
[[ -f $OUT/raw-val/validation.tfrecord-00000-of-00001 ]] || \
  $ETL -m kraken synth --out "$OUT/raw-val" --files 1 --scenes-per-file 100 --seed "$VAL_SEED" --split validation --workers 1
[[ -f $OUT/train/manifest.json ]] || make preprocess INPUT="$OUT/raw-train/*.tfrecord-*" OUTPUT="$OUT/train"
[[ -f $OUT/val/manifest.json ]] || make preprocess INPUT="$OUT/raw-val/*.tfrecord-*" OUTPUT="$OUT/val"
RUN=$OUT/run-${TAG:+$TAG-}seed$SEED
rm -rf "$RUN"
sed "s/^seed = .*/seed = $SEED/" "$CONFIG" > "$RUN.toml"
start=$(date +%s)
$TRAIN -m kraken train --config "$RUN.toml" --train "$OUT/train/manifest.json" \
  --validation "$OUT/val/manifest.json" --out "$RUN"
echo "train wall time: $(( $(date +%s) - start )) s"
$TRAIN -m kraken predict --checkpoint "$RUN/best.pt" --data "$OUT/val/manifest.json" --out "$RUN/model.ktb"
$TRAIN -m kraken predict --baseline constant-velocity --data "$OUT/val/manifest.json" --out "$RUN/cv.ktb"
for which in model cv; do
  $TRAIN -m kraken eval --predictions "$RUN/$which.ktb" --data "$OUT/raw-val/validation.tfrecord-*" \
    --json "$RUN/eval-$which.json" > /dev/null
done
$TRAIN - "$RUN" <<'PY'
import json, sys
run = sys.argv[1]
m, c = (json.load(open(f"{run}/eval-{w}.json")) for w in ("model", "cv"))
rows = [("average", m["average"], c["average"])] + [(t, m["by_type"][t], c["by_type"][t]) for t in m["by_type"]]
better = {"min_ade": -1, "min_fde": -1, "miss_rate": -1, "mean_average_precision": 1}
lost = 0
for name, a, b in rows:
    cells = []
    for k, sign in better.items():
        win = (a[k] - b[k]) * sign > 0
        tie = a[k] == b[k]
        lost += not (win or tie) and name in ("average", "TYPE_VEHICLE", "TYPE_PEDESTRIAN")
        cells.append(f"{k} {a[k]:.4f} vs {b[k]:.4f} {'win' if win else 'tie' if tie else 'LOSS'}")
    print(f"{name:<16} " + "; ".join(cells))
print("recipe: beats constant velocity on every required cell" if not lost else f"recipe: {lost} required cell(s) not won")
PY
