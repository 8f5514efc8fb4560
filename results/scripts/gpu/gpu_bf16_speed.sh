#!/usr/bin/env bash
# One device call (session 3, ~270 s: what the budget left after failed starts): the update in float32 (beside
# 1 / 5 processes stepping the library's cheetah_run env) and with a bfloat16 conv trunk, same card and call; then
# cheetah_run with 5 seeds whose envs step in THIS process (--env-workers off: one GL context instead of five).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
for p in float32 bfloat16; do
  rl=""; [ $p = float32 ] && rl="--render-load 1,5"
  timeout 100 python -m experiments.benchmark --batch-sizes 128 --precision $p $rl --replay-capacity 0 --windows 5 \
    --warmup 3 --out "$OUT/benchmark_$p.json" --plot none 2>&1 | grep -E "B=128 K=1|rendering"
done
timeout 140 python -m experiments.run --task cheetah_run --env-steps 8000 --seeds 5 --env-workers off --eval-every 0 \
  --eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name five_inproc \
  --no-progress 2>&1 | grep -v absl | tail -3
cp /tmp/runs/five_inproc/seed0/train.csv "$OUT/cheetah_5seeds_inprocess_seed0_train.csv"
