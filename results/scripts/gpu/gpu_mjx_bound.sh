#!/usr/bin/env bash
# What bounds the mjx env on the GPU, at 4,096 worlds for walker_walk, cheetah_run and ball_in_cup_catch (in
# that order, as far as the budget goes): the physics alone in MJX's JAX implementation and in MuJoCo Warp
# (--physics warp), the preset render (3x3 rays, shadows) on Warp physics, and 1 ray per pixel on JAX physics.
# Needs the mjx set-up (two calls: scripts/gpu/pack_site.sh).
# usage: bash results/scripts/gpu/gpu_mjx_bound.sh [BUDGET_S_PER_VARIANT]
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
b=${1:-90}
for v in "--physics-only" "--physics-only --physics warp" "--physics warp" "--spp 1"; do
  tag=$(echo "$v" | tr -d ' -')
  [[ "$v" == *warp* ]] || v="$v --physics jax"  # bench_env's default physics is auto (Warp on a GPU)
  timeout $((b + 45)) python -m experiments.bench_env --tasks walker_walk,cheetah_run,ball_in_cup_catch \
    --worlds 4096 --iters 5 --windows 3 --warmup 1 --budget-s "$b" $v --out "$OUT/env_mjx_$tag.json" 2>&1 \
    | grep -E "^\[env\]|rror|Traceback"
done
