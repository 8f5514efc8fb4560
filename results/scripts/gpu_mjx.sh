#!/usr/bin/env bash
# The 4th of the four device calls that carry warp-lang (../shared/device/README.md: `bundle.sh --warp`, calls
# 1-3 copy .wc1-.wc3 into /tmp/wc; call 4 carries [".wc4", ".whl", ".gl"], joins the wheel, runs the preamble
# with /tmp/wc/warp_lang*.whl added, then this script). Not run yet (session 4 had no device time left).
# 1. the mjx env alone: agent steps/s at 1k / 4k / 8k worlds, six tasks, against one dm-control env;
# 2. cheetah_run end to end on the mjx backend, 1 seed, 8K env steps (the dm-control number: 248 frames/s, H100).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 330 python -m experiments.bench_env --worlds 1024,4096,8192 --dmc 300 --out "$OUT/env_mjx.json" 2>&1 \
  | grep -E "^\[env\]|wrote|rror"
timeout 200 python -m experiments.run --task cheetah_run --env-backend mjx --env-steps 8000 --eval-every 0 \
  --eval-episodes 1 --checkpoint-every 0 --no-save-replay --no-video --log-dir /tmp/runs --run-name mjx_one \
  --no-progress 2>&1 | grep -v absl | tail -3
cp /tmp/runs/mjx_one/train.csv "$OUT/cheetah_mjx_one_train.csv"; cp /tmp/runs/mjx_one/timing.json "$OUT/cheetah_mjx_one_timing.json"
