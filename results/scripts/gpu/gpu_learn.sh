#!/usr/bin/env bash
# One device call: a multi-seed learning run; on timeout (SIGTERM) the run checkpoints and exits cleanly, and a
# later call on the same warm machine continues it with --resume. The CSVs and configs come back as one tarball.
# usage: bash results/scripts/gpu/gpu_learn.sh TASK SEEDS ENV_STEPS LIMIT_S [extra experiments.run flags]
set -u
task=$1; seeds=$2; steps=$3; lim=$4; shift 4
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
# a resume on the warm machine reuses the first call's compiled programs (session 19: 17 s to the first evaluation, not 57)
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
name="${task}_${seeds}seeds_${steps}$(echo "$@" | tr -d ' -')"
# each call's whole console output goes into the tarball (session 58 saw MuJoCo Warp's overflow warnings only in
# the last 25 lines); the call prints its tail, without Warp's warnings, and how many of them there were
mkdir -p /tmp/runs
log="/tmp/runs/${name}_console_$(date -u +%H%M%S).log"
if [ -d "/tmp/runs/$name" ]; then
  timeout -s TERM "$lim" python -m experiments.run --resume "/tmp/runs/$name" --env-steps "$steps" --no-progress "$@" > "$log" 2>&1
else
  timeout -s TERM "$lim" python -m experiments.run --task "$task" --seeds "$seeds" --env-steps "$steps" \
    --checkpoint-every 0 --no-video --log-dir /tmp/runs --run-name "$name" --no-progress "$@" > "$log" 2>&1
fi
grep -v -e absl -e overflow "$log" | tail -25
echo "[gpu_learn] $(grep -c overflow "$log") lines of the console name an overflow (MuJoCo Warp's buffers)"
grep overflow "$log" | grep -v "To disable" | sort | uniq -c | head -5
cd /tmp/runs && tar czf "$OUT/$name.tgz" --exclude=checkpoints --exclude=tb --exclude=videos "$name" \
  "${name}"_console_*.log && ls -la "$OUT"
