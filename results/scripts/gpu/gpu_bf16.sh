#!/usr/bin/env bash
# One device call (session 4, ~570 s): the update with a float32 and with a bfloat16 conv trunk (same card, same
# call), then the bfloat16 learning run to set against session 3's float32 one (cartpole_swingup, 3 seeds in one
# process, 100K env steps: `gpu_learn.sh cartpole_swingup 3 100000 LIMIT --conv-dtype bfloat16`).
# usage: bash results/scripts/gpu/gpu_bf16.sh [LEARN_LIMIT_S=460]
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
for p in float32 bfloat16; do
  timeout 80 python -m experiments.benchmark --batch-sizes 128 --precision $p --replay-capacity 0 --windows 5 \
    --warmup 3 --out "$OUT/benchmark_$p.json" --plot none 2>&1 | grep -E "B=128 K=1"
done
bash results/scripts/gpu/gpu_learn.sh cartpole_swingup 3 100000 "${1:-460}" --conv-dtype bfloat16
