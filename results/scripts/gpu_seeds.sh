#!/usr/bin/env bash
# One device call (after gpu_min.sh, on the same warm machine): the multi-seed update cost (vmap vs unrolled,
# 1/2/5/10 seeds) and cheetah_run end-to-end with 5 seeds in one process (compare with gpu_min.sh's 1 seed).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 150 python -m experiments.benchmark --batch-sizes 128 --seeds 1,2,5,10 --seed-strategies vmap,unroll \
  --replay-capacity 0 --windows 5 --out "$OUT/benchmark_seeds.json" --plot none 2>&1 | grep -v -i warning | tail -9
timeout 240 python -m experiments.run --task cheetah_run --env-steps 12000 --seeds 5 --eval-every 0 \
  --eval-episodes 2 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name five \
  --no-progress 2>&1 | grep -v absl | tail -6
cp /tmp/runs/five/seed0/timing.json "$OUT/cheetah_5seeds_timing.json"
cp /tmp/runs/five/seed0/train.csv "$OUT/cheetah_5seeds_seed0_train.csv"
