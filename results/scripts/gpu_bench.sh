#!/usr/bin/env bash
# GPU call A (device machine): update benchmark + background cost. Run from the project root after the
# preamble of ../shared/device/bundle.sh (carry .whl .gl). Results land in $OUT.
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
date -u
timeout 300 python -m experiments.benchmark --batch-sizes 128,256,512 --fused 1,4 \
  --out "$OUT/benchmark.json" --plot "$OUT/benchmark.png" 2>&1 | grep -v -i warning | tail -20
timeout 120 python -m experiments.show_backgrounds --machine "$(nvidia-smi --query-gpu=name --format=csv,noheader) host, NVIDIA EGL" --cost-frames 200 \
  --cost "$OUT/background_cost_gpu.json" 2>&1 | grep -v absl | tail -8
