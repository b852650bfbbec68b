#!/usr/bin/env bash
# CPU demo of training: synthetic scenes -> pipeline shards -> kraken train
# (configs/cpu-small.toml) -> kraken predict for the model and the constant-velocity baseline on
# held-out synthetic scenes -> plain minADE (mean over the 80 future steps, best of 6 modes,
# pooled over agents, printed by kraken predict) and the Waymo metrics (`kraken eval` against the
# synthetic TFRecords: minADE etc. at 3/5/8 s per object type and averaged).
#
#   tools/train_cpu_demo.sh                 # from the repo root; both environments built (make setup)
#   THROUGHPUT=1 tools/train_cpu_demo.sh    # also CPU samples/s of configs/small.toml and configs/paper.toml
#
# Data (under $OUT): 300 training scenes (seed 11) and 60 validation scenes
# (seed 23) from `kraken synth`, through `python -m pipelines.preprocess` (400 px rasters, 32
# scenes a shard). configs/cpu-small.toml reads data/demo/{train,val}/manifest.json: keep
# OUT=data/demo or pass --train/--validation.
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=${OUT:-data/demo}
RUN=${RUN:-$OUT/runs/cpu-small}
ETL="env CUDA_VISIBLE_DEVICES= .venv-etl/bin/python"
TRAIN=.venv-train/bin/python

# The TFRecords are made once; the shards every time (15 s), so they always match the current
# shard format (docs/FORMAT.md).
if [[ ! -f $OUT/raw-train/training.tfrecord-00002-of-00003 ]]; then
  $ETL -m kraken synth --out "$OUT/raw-train" --files 3 --scenes-per-file 100 --seed 11 --split training --workers 1
fi
if [[ ! -f $OUT/raw-val/validation.tfrecord-00000-of-00001 ]]; then
  $ETL -m kraken synth --out "$OUT/raw-val" --files 1 --scenes-per-file 60 --seed 23 --split validation --workers 1
fi
rm -rf "$OUT/train" "$OUT/val"
$ETL -m pipelines.preprocess --input "$OUT/raw-train/training.tfrecord-*" --output "$OUT/train" \
  --split training --scenes-per-shard 32 --direct_num_workers 1
$ETL -m pipelines.preprocess --input "$OUT/raw-val/validation.tfrecord-*" --output "$OUT/val" \
  --split validation --scenes-per-shard 32 --direct_num_workers 1

rm -rf "$RUN"
start=$(date +%s)
$TRAIN -m kraken train --config configs/cpu-small.toml --out "$RUN" \
  --train "$OUT/train/manifest.json" --validation "$OUT/val/manifest.json"
echo "train wall time: $(( $(date +%s) - start )) s"

$TRAIN -m kraken predict --checkpoint "$RUN/best.pt" --data "$OUT/val/manifest.json" --out "$RUN/val-model.ktb"
$TRAIN -m kraken predict --baseline constant-velocity --data "$OUT/val/manifest.json" --out "$RUN/val-cv.ktb"

for which in model cv; do
  echo "== kraken eval: $which"
  $TRAIN -m kraken eval --predictions "$RUN/val-$which.ktb" --data "$OUT/raw-val/validation.tfrecord-*" \
    --json "$RUN/metrics-$which.json" | tail -8
done

$TRAIN - "$RUN" <<'PY'
import json, sys
records = [json.loads(l) for l in open(f"{sys.argv[1]}/metrics.jsonl")]
train = [r for r in records if r["kind"] == "train"]
val = [r for r in records if r["kind"] == "val"]
rates = [r["samples_per_s"] for r in train[1:]]
print(f"train loss: first log {train[0]['loss']:.1f} (step {train[0]['step']}), last {train[-1]['loss']:.1f} "
      f"(step {train[-1]['step']}); median {sorted(rates)[len(rates) // 2]:.1f} samples/s")
best = min(val, key=lambda r: r["loss"])
print(f"validation: first minADE {val[0]['min_ade']:.3f} m (step {val[0]['step']}), best-loss step "
      f"{best['step']} minADE {best['min_ade']:.3f} m, loss {best['loss']:.1f}")
PY

if [[ ${THROUGHPUT:-0} == 1 ]]; then
  # Batch 2, 3 steps each, the first (start-up) step left out of the rate.
  $TRAIN tools/train_throughput.py configs/small.toml configs/paper.toml --device cpu --batch-size 2 --steps 3 \
    --train "$OUT/train/manifest.json"
fi
