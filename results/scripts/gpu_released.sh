#!/usr/bin/env bash
# The authors' released PyTorch code itself on the GPU machine, as a reference for issue 8's question (does AMBS with
# the paper's settings learn cheetah_run early?). Its run script's arguments (= the paper's Table 3, = our defaults),
# clean background (no --img_source), one seed. It has no resume, so a run is one call: AGENT_STEPS agent steps
# (cheetah: 10,000 = 40K env steps, ~9 min at its ~54 ms an update). Evaluation every 10 episodes (10K env steps),
# 5 episodes, as ours; eval.log is written as it goes, so a run cut by LIMIT_S keeps the evaluations it made.
# Needs .ref/ (scripts/pack_released.sh) and the dm-control preamble; carry [".whl", ".gl", ".ref"]. Dry-run on the
# CPU box (session 22, 520 agent steps at batch 8, with a cv2 stub since the GPU machine has OpenCV): trains, evaluates.
# usage: bash results/scripts/gpu_released.sh [AGENT_STEPS] [LIMIT_S] [TASK_DOMAIN] [TASK_NAME] [ACTION_REPEAT] [SEED]
set -u
steps=${1:-10000}; lim=${2:-560}; domain=${3:-cheetah}; task=${4:-run}; repeat=${5:-4}; seed=${6:-1}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site_ref .ref/wheels/*.whl || exit 1
export PYTHONPATH=/tmp/site_ref:$PWD/.ref/stubs:${PYTHONPATH:-}
rm -rf /tmp/ambs_ref /tmp/ambs_run && cp -r .ref/ambs /tmp/ambs_ref && cd /tmp/ambs_ref || exit 1
timeout -s TERM "$lim" python3 train.py --domain_name "$domain" --task_name "$task" --agent ambs --init_steps 1000 \
  --num_train_steps "$steps" --replay_buffer_capacity "$steps" --encoder_type pixel --decoder_type identity \
  --transition_model_type probabilistic --action_repeat "$repeat" --critic_tau 0.01 --encoder_tau 0.05 \
  --hidden_dim 1024 --encoder_feature_dim 100 --total_frames 1000 --num_layers 4 --num_filters 32 --batch_size 128 \
  --encoder_lr 5e-4 --decoder_lr 5e-4 --actor_lr 5e-4 --critic_lr 5e-4 --alpha_lr 1e-4 --alpha_beta 0.5 \
  --init_temperature 0.1 --num_eval_episodes 5 --eval_freq 10 --work_dir /tmp/ambs_run --adaptive_ratio \
  --sep_rew_dyn --sep_rew_ratio 0.5 --deep_metric --seed "$seed" 2>&1 | grep -E "^\| (eval|train)|rror|Traceback" | tail -40
mkdir -p "$OUT/released_${domain}_${task}_seed${seed}"
cp /tmp/ambs_run/*.log /tmp/ambs_run/args.json "$OUT/released_${domain}_${task}_seed${seed}/" 2>/dev/null
cat "$OUT/released_${domain}_${task}_seed${seed}/eval.log" 2>/dev/null
