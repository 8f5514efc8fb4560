#!/usr/bin/env bash
# The authors' released PyTorch code itself on the GPU machine, as a reference for issue 8's question (does AMBS with
# the paper's settings learn cheetah_run early?). Its run script's arguments (= the paper's Table 3, = our defaults),
# clean background (no --img_source), the seeds SEEDS (below). It has no resume, so a run is one call: up to AGENT_STEPS
# agent steps (cheetah: 10,000 = 40K env steps, ~9 min for one seed at its ~54 ms an update; three seeds side by side
# should reach ~25K in that time, not yet measured). Evaluation every 10 episodes (10K env steps),
# 5 episodes, as ours; eval.log is written as it goes, so a run cut by LIMIT_S keeps the evaluations it made.
# Needs .ref/ (scripts/gpu/pack_released.sh) and the dm-control preamble; carry [".whl", ".gl", ".ref"]. Before spending a
# call, scripts/gpu/check_released_deps.py checks here that every package it imports is on the GPU machine. Dry-run on the
# CPU box (session 22, 520 agent steps at batch 8, with a cv2 stub since the GPU machine has OpenCV; session 23, two
# seeds side by side): trains, evaluates.
# SEEDS: one seed, or several ("1 2 3"): several run as parallel processes on the one GPU (each its own work dir,
# nproc / SEEDS CPU threads each; the released update is launch-bound, so they share the card), each with the same LIMIT_S.
# usage: bash results/scripts/gpu/gpu_released.sh [AGENT_STEPS] [LIMIT_S] [TASK_DOMAIN] [TASK_NAME] [ACTION_REPEAT] [SEEDS]
set -u
steps=${1:-10000}; lim=${2:-560}; domain=${3:-cheetah}; task=${4:-run}; repeat=${5:-4}; seeds=${6:-1}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site_ref .ref/wheels/*.whl || exit 1
export PYTHONPATH=/tmp/site_ref:$PWD/.ref/stubs:${PYTHONPATH:-}
out=$OUT  # the work dirs live under $OUT, so a call cut short still returns the logs written so far
rm -rf /tmp/ambs_ref && cp -r .ref/ambs /tmp/ambs_ref && cd /tmp/ambs_ref || exit 1
n=$(echo $seeds | wc -w); threads=$(( $(nproc) / n )); [ "$threads" -lt 1 ] && threads=1
for seed in $seeds; do
  OMP_NUM_THREADS=$threads timeout -s TERM "$lim" python3 train.py --domain_name "$domain" --task_name "$task" \
    --agent ambs --init_steps 1000 \
    --num_train_steps "$steps" --replay_buffer_capacity "$steps" --encoder_type pixel --decoder_type identity \
    --transition_model_type probabilistic --action_repeat "$repeat" --critic_tau 0.01 --encoder_tau 0.05 \
    --hidden_dim 1024 --encoder_feature_dim 100 --total_frames 1000 --num_layers 4 --num_filters 32 --batch_size 128 \
    --encoder_lr 5e-4 --decoder_lr 5e-4 --actor_lr 5e-4 --critic_lr 5e-4 --alpha_lr 1e-4 --alpha_beta 0.5 \
    --init_temperature 0.1 --num_eval_episodes 5 --eval_freq 10 --work_dir "$out/released_${domain}_${task}_seed${seed}" --adaptive_ratio \
    --sep_rew_dyn --sep_rew_ratio 0.5 --deep_metric --seed "$seed" \
    > "$out/released_${domain}_${task}_seed${seed}.out" 2>&1 &
done
wait
for seed in $seeds; do
  d="$out/released_${domain}_${task}_seed${seed}"
  # its copy of its own agent source (code/) must not come back into this repository; the rest are empty dirs
  rm -rf "$d/code" "$d/model" "$d/buffer" "$d/video"
  grep -E "^\| (eval|train)|rror|Traceback" "$d.out" | tail -12 | sed "s/^/[seed $seed] /"
  echo "[seed $seed] eval.log:"; cat "$d/eval.log" 2>/dev/null
done
# a call brings back at most 8 files (session 57: three seeds' 12 came back as 8): the work dirs go back as one tarball
# beside the three .out files; a call cut before this line still returns the files written so far
(cd "$out" && tar czf "released_${domain}_${task}.tgz" released_${domain}_${task}_seed*/ && \
  rm -rf released_${domain}_${task}_seed*/) && ls -la "$out"
