#!/usr/bin/env bash
# Where the ~40 ms fixed cost of one mjx env call goes (session 16: ~45 ms a call for 3 cartpole worlds, session
# 5: 78 ms for 1,024): cartpole_swingup at 3 and 1,024 worlds, full call (physics + render) and physics alone, in
# MJX's JAX physics, in MuJoCo Warp, and in JAX physics with XLA's command buffers (CUDA graphs) also taking
# while loops. On the CPU one call of 8 RK4 steps compiles to ~550 kernels per step (4,400 a call), so a
# launch-bound physics is the guess to check. Needs the mjx set-up (two calls: scripts/gpu/pack_site.sh).
# usage: bash results/scripts/gpu/gpu_mjx_fixed.sh [BUDGET_S_PER_VARIANT] [WORLDS, default 3,1024] [TAGS]
# TAGS: a comma list of the variants to run (full,physicsonly,physicsonlyphysicswarp,graphs,graphsphysicsonly; default all)
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
b=${1:-40}; worlds=${2:-3,1024}; only=${3:-}
graphs="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
for v in "|" "|--physics-only" "$graphs|" "$graphs|--physics-only" "|--physics-only --physics warp"; do
  flags=${v%%|*}; args=${v#*|}
  tag=$(echo "${flags:+graphs}$args" | tr -d ' -'); tag=${tag:-full}
  if [ -n "$only" ] && [[ ",$only," != *",$tag,"* ]]; then continue; fi
  [[ "$args" == *warp* ]] || args="$args --physics jax"  # bench_env's default physics is auto (Warp on a GPU)
  XLA_FLAGS="$flags" timeout $((b + 60)) python -m experiments.bench_env --tasks cartpole_swingup --worlds "$worlds" \
    --iters 10 --windows 3 --warmup 2 --budget-s "$b" $args --out "$OUT/env_mjx_fixed_$tag.json" 2>&1 \
    | grep -E "^\[env\]|rror|Traceback"
done
