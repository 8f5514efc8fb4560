#!/usr/bin/env bash
# One device call (session 3): is there a CPU OpenGL (mesa) on the GPU host; the update in float32 and with a
# bfloat16 conv trunk (same card, same call); then the bfloat16 learning run to set against the float32 one
# (cartpole_swingup, 3 seeds, 100K env steps: `gpu_learn.sh cartpole_swingup 3 100000 545`).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
echo "mesa: $(ls /usr/lib/x86_64-linux-gnu 2>/dev/null | grep -i -E 'osmesa|swrast|mesa' | tr '\n' ' ')"
for p in float32 bfloat16; do
  rl=""; [ $p = float32 ] && rl="--render-load 1,5"
  timeout 130 python -m experiments.benchmark --batch-sizes 128 --precision $p $rl --replay-capacity 0 --windows 5 \
    --out "$OUT/benchmark_$p.json" --plot none 2>&1 | grep -E "B=128 K=1|rendering"
done
bash results/scripts/gpu_learn.sh cartpole_swingup 3 100000 "${1:-440}" --conv-dtype bfloat16
