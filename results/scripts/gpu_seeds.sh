#!/usr/bin/env bash
# One device call: the per-stage profile of the update, the multi-seed update cost (unrolled, the default, and
# vmap), cheetah_run with 5 seeds in one process (unrolled), and walker_walk end to end (1 seed).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 200 python -m experiments.benchmark --batch-sizes 128 --breakdown --seeds 1,2,5 --seed-strategies unroll,vmap \
  --replay-capacity 0 --windows 5 --out "$OUT/benchmark_seeds.json" --plot none 2>&1 | grep -v -i warning | tail -14
timeout 200 python -m experiments.run --task cheetah_run --env-steps 8000 --seeds 5 --eval-every 0 \
  --eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name five \
  --no-progress 2>&1 | grep -v absl | tail -4
cp /tmp/runs/five/seed0/train.csv "$OUT/cheetah_5seeds_unroll_seed0_train.csv"
timeout 150 python -m experiments.run --task walker_walk --env-steps 14000 --eval-every 0 --eval-episodes 1 \
  --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name walker --no-progress 2>&1 \
  | grep -v absl | tail -3
cp /tmp/runs/walker/train.csv "$OUT/walker_walk_train.csv"
