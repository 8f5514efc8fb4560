#!/usr/bin/env bash
# One device call: benchmark, background cost on the GPU host, end-to-end frames/s of cheetah_run and walker_walk.
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 170 python -m experiments.benchmark --batch-sizes 128,256,512 --fused 1,4 \
  --out "$OUT/benchmark.json" --plot "$OUT/benchmark.png" 2>&1 | grep -v -i warning | tail -12
timeout 45 python -m experiments.show_backgrounds --machine "$(nvidia-smi --query-gpu=name --format=csv,noheader) host, NVIDIA EGL" \
  --cost-frames 200 --cost "$OUT/background_cost_gpu.json" 2>&1 | grep -v absl | tail -4
run() {  # task env_steps timeout files...
  t=$1; n=$2; lim=$3; shift 3
  timeout "$lim" python -m experiments.run --task "$t" --env-steps "$n" --eval-every 10000 --checkpoint-every 0 \
    --no-save-replay --log-dir /tmp/runs --run-name "$t" --no-progress 2>&1 | grep -v absl | tail -8
  for f in "$@"; do cp "/tmp/runs/$t/$f" "$OUT/${t}_$f" 2>/dev/null; done
}
run cheetah_run 20000 100 timing.json train.csv eval.csv
run walker_walk 20000 80 timing.json train.csv
