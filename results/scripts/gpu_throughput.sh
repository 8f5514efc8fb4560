#!/usr/bin/env bash
# GPU call B: end-to-end experiments.run on the GPU machine. cheetah_run (AR 4) for 100,000 env steps (its
# first 20,000 give the throughput figure; the rest a first learning curve) and walker_walk (AR 2) for 20,000.
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
run() {  # task env_steps timeout
  timeout "$3" python -m experiments.run --task "$1" --env-steps "$2" --eval-every 10000 --checkpoint-every 0 \
    --no-save-replay --log-dir /tmp/runs --run-name "$1" --no-progress 2>&1 | grep -v absl | tail -14
  for f in timing.json train.csv eval.csv; do cp "/tmp/runs/$1/$f" "$OUT/${1}_$f" 2>/dev/null; done
}
run walker_walk 20000 150
run cheetah_run 100000 390
python - <<'PY'
import json, os
for t in ("walker_walk", "cheetah_run"):
    p = os.path.join(os.environ["OUT"], f"{t}_timing.json")
    if os.path.exists(p):
        d = json.load(open(p))
        print(t, d["steady_state"], "overall fps", round(d["env_frames_per_s_overall"]))
PY
