#!/usr/bin/env bash
# The mjx env alone on the GPU (issue 11): agent steps/s at 1k / 4k / 8k worlds for the six tasks (every task at
# 4,096 first, so the time budget cuts world counts, not tasks), against one dm-control env per task.
# Needs warp-lang and mujoco-mjx on the GPU machine: the two set-up calls of scripts/gpu/pack_site.sh (or the four
# of ../shared/device/README.md, `bundle.sh --warp`).
# usage: bash results/scripts/gpu/gpu_mjx.sh [BUDGET_S] [WORLDS (default 4096,1024,8192)] [TASKS (default: the six)]
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u
timeout 440 python -m experiments.bench_env --worlds "${2:-4096,1024,8192}" ${3:+--tasks $3} --worlds-first \
  --budget-s "${1:-420}" --dmc 300 --out "$OUT/env_mjx.json" 2>&1 | grep -E "^\[env\]|wrote|rror|Traceback" | tail -40
