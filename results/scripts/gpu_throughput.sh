#!/usr/bin/env bash
# GPU call B: end-to-end experiments.run throughput over 20,000 env steps, cheetah_run (AR 4) and walker_walk (AR 2).
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
for t in cheetah_run walker_walk; do
  timeout 200 python -m experiments.run --task $t --env-steps 20000 --eval-every 10000 --checkpoint-every 0 \
    --no-save-replay --log-dir /tmp/runs --run-name $t --no-progress 2>&1 | grep -v absl | tail -5
  cp /tmp/runs/$t/timing.json "$OUT/timing_$t.json"; cp /tmp/runs/$t/train.csv "$OUT/train_$t.csv"
done
python - <<'PY'
import json, os
for t in ("cheetah_run", "walker_walk"):
    d = json.load(open(os.path.join(os.environ["OUT"], f"timing_{t}.json")))
    print(t, "steady fps", d["steady_state"], "overall", round(d["env_frames_per_s_overall"]))
PY
