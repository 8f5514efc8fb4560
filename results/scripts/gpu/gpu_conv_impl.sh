#!/usr/bin/env bash
# Issue 74 step 4: the whole update with each conv implementation, float32 and bfloat16, on the same card in one
# call: experiments.benchmark at batch 128 (and 256), the host-chosen schedule, replay timing off.
#   bash results/scripts/gpu/gpu_conv_impl.sh [IMPLS] [PRECISIONS] [BATCHES]
#   defaults: "xla pallas_first pallas"  "float32 bfloat16"  128,256
# Writes $OUT/bench_<precision>_<impl>.json (+ .log) and prints each run's K=1 rows.
set -u
impls=${1:-"xla pallas_first pallas"}; precs=${2:-"float32 bfloat16"}; batches=${3:-128,256}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null; date -u
quick=""; [ "${CONV_IMPL_QUICK:-0}" = 1 ] && quick="--quick"
for p in $precs; do
  for i in $impls; do
    f="$OUT/bench_${p}_${i}"
    timeout "${CONV_IMPL_TIMEOUT:-150}" python -m experiments.benchmark --batch-sizes "$batches" --precision "$p" \
      --conv-impl "$i" --schedules host --replay-capacity 0 --windows 5 --warmup 3 $quick \
      --out "$f.json" --plot none > "$f.log" 2>&1
    echo "[$p $i] rc=$?"; grep -E "K=1" "$f.log" | head -4
  done
done
