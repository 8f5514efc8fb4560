#!/usr/bin/env bash
# SLAC's update before and after a change, both on one card in one call (this project's rule for speed claims):
#   bash results/scripts/gpu/gpu_slac_speed.sh BEFORE_COMMIT [benchmark flags...]
# Times `experiments.benchmark --agent slac --batch-sizes 256` at BEFORE_COMMIT (a `git archive` of it under
# /tmp/slac_before) and in this tree, alternating twice so drift shows, and this tree with --precision bfloat16.
# The order puts the most wanted first, for a call cut short (session 79's was): before 1, after 1, a profile of this
# tree's pre-training update as the loop runs it on a GPU (--schedule host: $OUT/profile_slac_pretrain_after.json,
# its kernel table printed), before 2, after 2, the same profile of the before tree (profile_slac_pretrain_before.json;
# a tree before the host-chosen pre-training switch compiles it as a lax.cond whatever the schedule), bfloat16, and
# this tree's profile under --schedule cond (profile_slac_pretrain_after_cond.json: the lax.cond kept, so the two
# after profiles part the switch's share from the rest of the change).
# Writes $OUT/slac_{before,after}_{1,2}.json and $OUT/slac_after_bf16.json, one printed line each; the consoles go to
# /tmp/slac_speed_logs (a failing step prints its tail), so $OUT holds at most these eight files.
# Extra flags go to every benchmark (a CPU dry run: --quick --tiny-net --iters 2 --windows 2 --warmup 1).
set -eu
before=$1; shift
out=${OUT:?set OUT}
rm -rf /tmp/slac_before && mkdir -p /tmp/slac_before
git archive "$before" | tar -x -C /tmp/slac_before
git rev-parse "$before" > /tmp/slac_before/REVISION  # its JSONs' git_commit (an export has no .git)
site=${SITE:-/tmp/site}
logs=/tmp/slac_speed_logs; mkdir -p "$logs"
bench() {  # TREE OUT_JSON [flags...]
  local tree=$1 json=$2; shift 2; local log=$logs/$(basename "${json%.json}").log
  (cd "$tree" && PYTHONPATH="$site:$tree" python -m experiments.benchmark --agent slac --batch-sizes 256 \
     --replay-capacity 0 --plot none --out "$json" "$@" > "$log" 2>&1) || { tail -5 "$log"; return 1; }
  python -c "import json,sys; r=json.load(open(sys.argv[1])); x=r['records'][0]; print(sys.argv[1].split('/')[-1], \
r['device_kind'] if 'device_kind' in r else '', r['config']['precision'], 'B', x.get('batch_size'), \
'ms/update %.3f' % x['ms_per_update'])" "$json"
}
profile() {  # TREE SIDE SCHEDULE: the kernels and gaps of that tree's pre-training update; PROFILE_FLAGS: a dry run's
  local tree=$1 side=$2 schedule=$3
  (cd "$tree" && PYTHONPATH="$site:$tree" python -m experiments.profile_update --agent slac --slac-pretrain \
     --schedule "$schedule" --batch-size 256 --updates 20 --out "$out/profile_slac_pretrain_$side.json" ${PROFILE_FLAGS:-} \
     > "$logs/profile_$side.log" 2>&1) \
    && grep -A16 "^profile:" "$logs/profile_$side.log" || tail -5 "$logs/profile_$side.log"
}
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || true
git log -1 --format=%h 2>/dev/null || true
bench /tmp/slac_before "$out/slac_before_1.json" "$@"
bench "$PWD" "$out/slac_after_1.json" "$@"
profile "$PWD" after host
bench /tmp/slac_before "$out/slac_before_2.json" "$@"
bench "$PWD" "$out/slac_after_2.json" "$@"
profile /tmp/slac_before before host
bench "$PWD" "$out/slac_after_bf16.json" --precision bfloat16 "$@"
# last: this tree's pre-training update with the switch a lax.cond (the host round trip kept)
profile "$PWD" after_cond cond
