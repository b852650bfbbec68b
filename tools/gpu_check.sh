#!/usr/bin/env bash
# GPU readiness: the paper-size Kraken for a few hundred steps with bf16 autocast and
# with fp16 + GradScaler on one GPU, then DDP over nccl through torchrun on every visible GPU;
# pinned batches, non-blocking copies. Prints one JSON line per run: samples/s and peak GPU memory.
#
#   tools/gpu_check.sh                 # STEPS=200 BATCH=8 by default
#   STEPS=300 BATCH=16 tools/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv-train/bin/python}
STEPS=${STEPS:-200}
BATCH=${BATCH:-8}
NGPU=$($PY -c 'import torch; print(torch.cuda.device_count())')
if [[ $NGPU -lt 1 ]]; then echo "gpu_check: no CUDA device" >&2; exit 1; fi
$PY -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda, torch.cuda.get_device_name(0))'
$PY tools/gpu_check.py --steps "$STEPS" --batch-size "$BATCH"
$PY -m torch.distributed.run --standalone --nproc_per_node "$NGPU" tools/gpu_check.py --steps "$((STEPS / 2))" \
  --batch-size "$BATCH" --precisions bf16 --ddp
