#!/usr/bin/env bash
# Issue 78's learning checks: SLAC and DrQ + PSEs on cartpole_swingup and cheetah_run, several seeds each, as
# detached processes sharing one GPU (setsid: they run on across device calls while the machine stays warm). DrQ +
# PSEs needs a trained policy, so each task's PSEs chain first trains a one-seed DrQ policy for POLICY_STEPS env
# steps, then runs drq_pses from that run directory. Snapshots and waiting are gpu_diag.sh's (the same DIAG_ROOT).
#   bash results/scripts/gpu/gpu_baselines.sh start ENV_STEPS SEEDS POLICY_STEPS WAIT_S [TASK...]   launch, wait
#   bash results/scripts/gpu/gpu_baselines.sh wait WAIT_S                                             wait, snapshot
#   bash results/scripts/gpu/gpu_baselines.sh stop                                                    SIGINT, then kill
#   bash results/scripts/gpu/gpu_baselines.sh dry [TASK...]                                           the commands only
# BASELINES picks the chains (default "slac drq_pses"), or PAIRS names agent:task[:seeds[:first_seed]] chains
# ("slac:cartpole_swingup:1 drq_pses:cheetah_run": both on one card, the TASK arguments unread, SEEDS where a chain
# names none; "slac:cheetah_run:1:0 slac:cheetah_run:1:1": seeds 0 and 1 as two processes, runs named
# cheetah_run-slac-seed0 and -seed1); SLAC_EXTRA adds flags to the SLAC runs (e.g.
# "--catchup-updates 20000 --slac-pretrain-updates 20000"), PSES_EXTRA to the DrQ + PSEs runs (e.g.
# "--pses-embedding critic --no-representation-trunk-grad"; not to the DrQ policy run). Agent slac_authors_order (PAIRS
# only) is SLAC with SLAC_EXTRA and --slac-update-order released, run <task>-slac_authors_order. Agent drq (PAIRS only, e.g.
# "drq_pses:cheetah_run drq:cheetah_run") runs DrQ itself alongside as the same-settings reference, DRQ_EXTRA its flags.
# Stop runs with `stop`, never an inline `pkill -f "experiments.run --task"`: that pattern is in the device
# call's own command line, so it kills the call's shell (session 66, as in session 62).
set -u
export DIAG_ROOT=${DIAG_ROOT:-/tmp/baselines}
here=$(dirname "$0")
# one run: TASK NAME ENV_STEPS [flags...]; its console into NAME.log
run() {
  local task=$1 name=$2 steps=$3; shift 3
  JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache/$name python -m experiments.run --task "$task" --env-steps "$steps" \
    --checkpoint-every 0 --no-video --log-dir "$DIAG_ROOT" --run-name "$name" --no-progress "$@" \
    > "$DIAG_ROOT/$name.log" 2>&1 < /dev/null
}
export -f run
chain() {  # one detached chain: AGENT TASK STEPS SEEDS POLICY_STEPS [FIRST_SEED]
  # FIRST_SEED (slac, drq): the chain's seeds start there (--seed) and its run is named <task>-<agent>-seed<N>, so
  # two chains of one agent and task can share the card
  local a=$1 t=$2 steps=$3 seeds=$4 psteps=$5 s0=${6:-} name=$2-$1 first=""
  if [ -n "$s0" ]; then
    [ "$a" != drq_pses ] || { echo "[baselines] drq_pses takes no first seed (its policy run would be shared)" >&2
                               return 2; }
    name=$t-$a-seed$s0 first="--seed $s0"
  fi
  case $a in
    slac)  # SLAC's batch (docs/SLAC.md)
      echo "run $t $name $steps --agent slac --batch-size 256 --seeds $seeds $first ${SLAC_EXTRA:-}";;
    slac_authors_order)  # the same with the SLAC authors' code's update order (one tape), beside a slac chain
      echo "run $t $name $steps --agent slac --batch-size 256 --seeds $seeds $first ${SLAC_EXTRA:-}" \
           "--slac-update-order released";;
    drq_pses)
      echo "run $t ${t}-drq_policy $psteps --agent drq && run $t ${t}-drq_pses $steps --agent drq_pses" \
           "--seeds $seeds --pses-policy $DIAG_ROOT/${t}-drq_policy ${PSES_EXTRA:-}";;
    drq)  # DrQ itself in the same settings: the reference DrQ + PSEs is compared with
      echo "run $t $name $steps --agent drq --seeds $seeds $first ${DRQ_EXTRA:-}";;
    *) echo "[baselines] unknown agent $a (slac, slac_authors_order, drq_pses, drq)" >&2; return 2;;
  esac
}
chains() {  # the commands, one detached chain a line: PAIRS ("slac:cartpole_swingup drq_pses:cheetah_run") if
  # set, else every BASELINES agent on every TASK
  local steps=$1 seeds=$2 psteps=$3 a t p n; shift 3
  if [ -n "${PAIRS:-}" ]; then
    for p in $PAIRS; do  # agent:task[:seeds[:first_seed]]
      IFS=: read -r a t n s0 <<< "$p"
      chain "$a" "$t" "$steps" "${n:-$seeds}" "$psteps" "${s0:-}" || return 2
    done; return 0
  fi
  for t in "$@"; do
    for a in ${BASELINES:-slac drq_pses}; do chain "$a" "$t" "$steps" "$seeds" "$psteps" || return 2; done
  done
}
cmd=$1; shift
case $cmd in
  dry) [ $# -gt 0 ] || set -- cartpole_swingup cheetah_run; chains 100000 3 30000 "$@";;
  start)
    steps=$1; seeds=$2; psteps=$3; wait_s=$4; shift 4
    [ $# -gt 0 ] || set -- cartpole_swingup cheetah_run
    export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
    nvidia-smi --query-gpu=name --format=csv,noheader; date -u; git log -1 --format=%h 2>/dev/null
    mkdir -p "$DIAG_ROOT"
    chains "$steps" "$seeds" "$psteps" "$@" | while read -r line; do
      setsid nohup bash -c "$line" > /dev/null 2>&1 < /dev/null &
      echo $! >> "$DIAG_ROOT/pids"  # the chain's shell: gpu_diag.sh's wait follows it from its launch on
      echo "[baselines] $line"
    done
    bash "$here/gpu_diag.sh" wait "$wait_s";;
  wait) bash "$here/gpu_diag.sh" wait "$1";;
  stop) pkill -INT -f "experiments[.]run --task"; sleep 20; pkill -9 -f "experiments[.]run --task"
        bash "$here/gpu_diag.sh" wait 0;;  # its snapshot: the runs' last rows and the tarball
  *) echo "usage: see the header of $0" >&2; exit 2;;
esac
