#!/usr/bin/env bash
# What bounds the mjx env on the GPU: cheetah_run and walker_walk at 4,096 worlds without rendering, and rendered
# with 1 ray per pixel (the preset: 3x3, shadows). Needs the warp-carrying set-up (see gpu_mjx.sh).
# usage: bash results/scripts/gpu_mjx_bound.sh
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
for v in physics "--spp 1" "--spp 1 --no-shadows"; do
  flag=$v; [ "$v" = physics ] && flag=--physics-only
  tag=$(echo "$v" | tr -d ' -')
  timeout 100 python -m experiments.bench_env --tasks cheetah_run,walker_walk --worlds 4096 $flag \
    --out "$OUT/env_mjx_$tag.json" 2>&1 | grep -E "^\[env\]|rror|Traceback"
done
