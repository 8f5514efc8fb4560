#!/usr/bin/env bash
# The shortest complete benchmark call (~150 s; for a budget too small for gpu_bench_full.sh): the float32 update at
# batch 128 / 256 / 512 (K = 1) and the replay, on one card. usage: bash results/scripts/gpu/gpu_bench_lite.sh
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 200 python -m experiments.benchmark --batch-sizes 128,256,512 --windows 6 \
  --out "$OUT/benchmark_float32.json" --plot "$OUT/benchmark_float32.png" 2>&1 | grep -v -i warning | tail -14
# cut short by the time limit: the JSON holds every record timed so far ("complete": false); draw its plot
[ -s "$OUT/benchmark_float32.png" ] || python -m experiments.benchmark --replot "$OUT/benchmark_float32.json" \
  --plot "$OUT/benchmark_float32.png" 2>&1 | tail -1
