#!/usr/bin/env bash
# One device call: vmapped multi-seed update cost (1, 2, 5, 10 seeds) and cheetah_run end-to-end frames/s with
# 5 seeds in one process against 1 seed, on the same card.
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 260 python -m experiments.benchmark --batch-sizes 128 --seeds 1,2,5,10 --seed-strategies vmap,unroll --replay-capacity 0 --windows 5 \
  --out "$OUT/benchmark_seeds.json" --plot none 2>&1 | grep -v -i warning | tail -8
run() {  # name timeout args...
  name=$1; lim=$2; shift 2
  timeout "$lim" python -m experiments.run --task cheetah_run --eval-every 10000 --checkpoint-every 0 \
    --no-save-replay --no-video --log-dir /tmp/runs --run-name "$name" --no-progress "$@" 2>&1 | grep -v absl | tail -6
}
run single 100 --env-steps 20000
cp /tmp/runs/single/timing.json "$OUT/cheetah_1seed_timing.json"
run five 300 --env-steps 20000 --seeds 5
cp /tmp/runs/five/seed0/timing.json "$OUT/cheetah_5seeds_timing.json"
cp /tmp/runs/five/seed0/train.csv "$OUT/cheetah_5seeds_seed0_train.csv"
