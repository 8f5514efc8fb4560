#!/usr/bin/env bash
# Device calls of session 3 (each under the 600 s call limit):
#   bash results/scripts/gpu/gpu_seeds.sh bench   the update's per-stage profile, the update beside 1 / 5 rendering
#                                             processes, the unrolled multi-seed update for 1, 2, 5, 10 seeds, and
#                                             walker_walk end to end (1 seed, 14K env steps)
#   bash results/scripts/gpu/gpu_seeds.sh five    cheetah_run with 5 seeds in one process (unrolled update, 5 workers)
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
case "${1:-bench}" in
bench)
  timeout 330 python -m experiments.benchmark --batch-sizes 128 --breakdown --render-load 1,5 --seeds 1,2,5,10 \
    --seed-strategies unroll --replay-capacity 0 --windows 5 --out "$OUT/benchmark_seeds.json" --plot none 2>&1 \
    | grep -v -i warning | tail -24
  timeout 150 python -m experiments.run --task walker_walk --env-steps 14000 --eval-every 0 --eval-episodes 1 \
    --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name walker --no-progress 2>&1 \
    | grep -v absl | tail -3
  cp /tmp/runs/walker/train.csv "$OUT/walker_walk_train.csv"; cp /tmp/runs/walker/timing.json "$OUT/walker_walk_timing.json"
  ;;
five)
  timeout 200 python -m experiments.run --task cheetah_run --env-steps 8000 --seeds 5 --eval-every 0 \
    --eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name five \
    --no-progress 2>&1 | grep -v absl | tail -4
  cp /tmp/runs/five/seed0/train.csv "$OUT/cheetah_5seeds_unroll_seed0_train.csv"
  cp /tmp/runs/five/seed0/timing.json "$OUT/cheetah_5seeds_unroll_seed0_timing.json" 2>/dev/null
  cp /tmp/runs/five/timing.json "$OUT/cheetah_5seeds_unroll_timing.json" 2>/dev/null
  ls /tmp/runs/five
  ;;
esac
