#!/usr/bin/env bash
# An mjx learning run that first finds its fastest configuration. The first call on a machine times the mjx env
# call (scripts/gpu_mjx_fixed.sh at the run's worlds: full, physics alone, XLA command buffers, Warp physics; the
# JSONs come back), picks with scripts/mjx_pick.py, keeps the pick in /tmp/mjx_pick and starts the run with it for
# the rest of LIMIT_S; a later call on the same warm machine resumes the run with the same pick. Needs the mjx
# set-up (scripts/pack_site.sh: two calls).
# usage: bash results/scripts/gpu_mjx_learn.sh TASK SEEDS ENV_STEPS LIMIT_S [FIXED_BUDGET_S, default 12]
set -u
task=$1; seeds=$2; steps=$3; lim=$4; fb=${5:-12}
t0=$(date +%s)
if [ ! -f /tmp/mjx_pick ]; then
  bash results/scripts/gpu_mjx_fixed.sh "$fb" "$seeds" full,physicsonly,graphs,physicsonlyphysicswarp
  python3 results/scripts/mjx_pick.py "$OUT" > /tmp/mjx_pick.new && mv /tmp/mjx_pick.new /tmp/mjx_pick
fi
flags=$(sed -n 1p /tmp/mjx_pick); args=$(sed -n 2p /tmp/mjx_pick)
rest=$((lim - ($(date +%s) - t0)))
echo "[mjx_learn] XLA_FLAGS='$flags' extra='$args' for ${rest}s"
XLA_FLAGS="$flags" bash results/scripts/gpu_learn.sh "$task" "$seeds" "$steps" "$rest" --env-backend mjx $args
