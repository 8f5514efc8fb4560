#!/usr/bin/env bash
# End to end with 10 seeds in one process (issue 11): cheetah_run, the mjx backend against dm-control worker
# processes, same card and call. 8,000 env steps each (one seed-phase episode, one with the catch-up updates,
# then steady-state episodes, whose median frame rate timing.json reports). Needs the warp-carrying set-up.
# usage: bash results/scripts/gpu_e2e10.sh [LIMIT_S per run]
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
for b in mjx dmc; do
  timeout -s TERM "${1:-270}" python -m experiments.run --task cheetah_run --seeds 10 --env-backend $b \
    --env-steps 8000 --seed-steps 250 --eval-every 0 --eval-episodes 1 --checkpoint-every 0 --no-save-replay \
    --no-video --log-dir /tmp/runs --run-name e2e10_$b --no-progress 2>&1 | grep -v absl | tail -4
  mkdir -p "$OUT/e2e10_$b"
  for k in 0 1 2 3 4 5 6 7 8 9; do
    cp /tmp/runs/e2e10_$b/seed$k/train.csv "$OUT/e2e10_$b/seed${k}_train.csv" 2>/dev/null
  done
  cp /tmp/runs/e2e10_$b/seed0/timing.json "$OUT/e2e10_$b/seed0_timing.json" 2>/dev/null
  python - "$b" <<'PY'
import json, sys
from pathlib import Path
p = Path(f"/tmp/runs/e2e10_{sys.argv[1]}/seed0/timing.json")
if p.exists():
    t = json.loads(p.read_text()); s = t["steady_state"]
    print(f"[e2e] {sys.argv[1]}: {s['env_frames_per_s_all_seeds']} frames/s all seeds; env {s['env_ms_per_agent_step']} "
          f"ms, learner {s['learner_wait_ms_per_agent_step']} ms per agent step; wall {t['wall_s']:.0f} s")
else:
    print(f"[e2e] {sys.argv[1]}: no timing.json (cut by the limit)")
PY
done
