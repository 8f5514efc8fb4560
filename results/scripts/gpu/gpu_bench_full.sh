#!/usr/bin/env bash
# One device call (issue 6): the full benchmark on one card: float32 at batch 128 / 256 / 512 with K = 1 and 4
# fused updates and the replay; (bf16) the bfloat16 conv trunk at the same batch sizes; and lax.map over 5 / 10 seeds
# (one seed's update compiled once, run N times in one call) at batch 128.
# usage: bash results/scripts/gpu/gpu_bench_full.sh [bf16]   (bf16: also the bfloat16 trunk; needs the dm-control preamble)
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 200 python -m experiments.benchmark --batch-sizes 128,256,512 --fused 1,4 \
  --out "$OUT/benchmark_float32.json" --plot "$OUT/benchmark_float32.png" 2>&1 | grep -v -i warning | tail -14
# cut short by the time limit: the JSON holds every record timed so far ("complete": false); draw its plot
[ -s "$OUT/benchmark_float32.png" ] || python -m experiments.benchmark --replot "$OUT/benchmark_float32.json" \
  --plot "$OUT/benchmark_float32.png" 2>&1 | tail -1
[ "${1:-}" = bf16 ] && timeout 130 python -m experiments.benchmark --batch-sizes 128,256,512 --precision bfloat16 \
  --replay-capacity 0 --out "$OUT/benchmark_bfloat16.json" --plot none 2>&1 | grep -v -i warning | tail -6
timeout 110 python -m experiments.benchmark --batch-sizes 128 --seeds 5,10 --seed-strategies map \
  --replay-capacity 0 --windows 5 --warmup 2 --out "$OUT/benchmark_seeds.json" --plot none 2>&1 \
  | grep -v -i warning | tail -8
