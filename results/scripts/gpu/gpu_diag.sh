#!/usr/bin/env bash
# The cheetah_run diagnosis (issue 73): AMBS variants one change apart, all at once on one GPU, each a detached
# multi-seed process (setsid), so they run on across device calls while the machine stays warm; every call
# returns a snapshot of their CSVs. The processes share the card: one update at batch 128 leaves it idle part of
# the time, and the variants fill each other's gaps.
#   bash results/scripts/gpu/gpu_diag.sh start ENV_STEPS SEEDS WAIT_S VARIANT...   launch, wait, snapshot
#   bash results/scripts/gpu/gpu_diag.sh wait WAIT_S                                wait (until all end), snapshot
#   bash results/scripts/gpu/gpu_diag.sh flags VARIANT                              the variant's flags (dry run)
# Variants: ambs ambs_bf16 drq drq_bf16 rep0 rep_head rep_head_bf16 model0 meta0 fixed_c no_c no_f dbc_weights paper (see flags_of).
set -u
root=${DIAG_ROOT:-/tmp/diag}
flags_of() {
  case $1 in
    ambs) echo "";;                                                     # the released code's AMBS
    ambs_bf16) echo "--conv-dtype bfloat16";;                          # the same, bfloat16 conv trunk
    drq) echo "--agent drq";;                                           # no representation loss, 50-d embedding
    rep0) echo "--representation-weight 0 --model-weight 0";;           # no representation gradient; split + c kept
    rep_head) echo "--no-representation-trunk-grad";;                   # representation loss kept out of the trunk
    rep_head_bf16) echo "--no-representation-trunk-grad --conv-dtype bfloat16";;  # the same, bfloat16 conv trunk
    drq_bf16) echo "--agent drq --conv-dtype bfloat16";;                # DrQ, bfloat16 conv trunk
    model0) echo "--model-weight 0";;                                   # l(Theta) kept, the model loss weighted 0
    meta0) echo "--representation-weight 0";;                           # the model loss kept, l(Theta) weighted 0
    fixed_c|no_c|no_f|dbc_weights) echo "--ablation $1";;
    paper) echo "--loss-form paper";;
    *) echo "unknown variant $1" >&2; return 1;;
  esac
}
snapshot() {
  nvidia-smi --query-gpu=name,utilization.gpu,memory.used --format=csv,noheader
  for d in "$root"/*/; do
    v=$(basename "$d")
    for s in "$d"seed*/ "$d"; do  # a one-seed run keeps its CSVs at the top of its folder
      [ -f "$s/train.csv" ] || continue
      last=$(tail -1 "$s/train.csv" | cut -d, -f1,4,5)
      ev=$(tail -n +2 "$s/eval.csv" 2>/dev/null | cut -d, -f1,4 | tr '\n' ' ')
      n=$(basename "$s"); [ "$n" = "$v" ] && n=seed
      echo "[diag] $v $n: last train (env_step,return,fps) $last | eval $ev"
    done
    grep -h -i -E "error|Traceback" "$root/$v.log" 2>/dev/null | head -3
  done
  (cd "$root" && tar czf "$OUT/diag.tgz" --exclude=checkpoints --exclude=tb --exclude=videos .)
  ls -la "$OUT"
}
running() {  # whether a launched run still goes: one of the PIDs `start` wrote to $root/pids (each its run's or
  # chain's process, there from its launch on, so a wait right after the launch sees it before its python starts;
  # session 82's start returned at once), else, where no start wrote any, an experiments.run process
  local p
  if [ -s "$root/pids" ]; then
    for p in $(cat "$root/pids"); do
      ps -o stat= -p "$p" 2>/dev/null | grep -qv '^Z' && return 0  # alive, not a zombie left unreaped
    done
    return 1
  fi
  pgrep -f "experiments[.]run --task" > /dev/null
}
wait_for() {  # until every launched run has ended or $1 seconds have passed (checked every POLL_S, default 10)
  local end=$((SECONDS + $1))
  while [ $SECONDS -lt $end ]; do
    running || { echo "[diag] all runs ended"; return 0; }
    sleep "${POLL_S:-10}"
  done
}
cmd=$1; shift
case $cmd in
  flags) flags_of "$1";;
  start)
    steps=$1; seeds=$2; wait_s=$3; shift 3
    export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
    nvidia-smi --query-gpu=name --format=csv,noheader; date -u; git log -1 --format=%h 2>/dev/null
    mkdir -p "$root"
    for v in "$@"; do
      f=$(flags_of "$v") || exit 1
      # shellcheck disable=SC2086
      JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache/$v setsid nohup python -m experiments.run --task "${DIAG_TASK:-cheetah_run}" \
        --seeds "$seeds" --env-steps "$steps" --checkpoint-every 0 --no-video --log-dir "$root" --run-name "$v" \
        --no-progress $f > "$root/$v.log" 2>&1 < /dev/null &
      echo $! >> "$root/pids"
      echo "[diag] $v: $f"
    done
    wait_for "$wait_s"; snapshot;;
  wait) wait_for "$1"; snapshot;;
  *) echo "usage: see the header of $0" >&2; exit 2;;
esac
