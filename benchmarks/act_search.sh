#!/usr/bin/env bash
# ACT 128/512 on keypoint Push-T (configs/pusht_keypoints_act.json, chunk 16 / 8), its optimiser searched as
# the flows' was: AdamW with ACT's weight decay 1e-4 and clip 10, a cosine schedule with 500 warm-up steps
# down to 1% of the peak (LeRobot's cosine_decay_with_warmup, --use_policy_training_preset=false), a
# checkpoint every 2,000 steps. Jobs are pusht_evidence.py's: act:lr<LR>[kl1]:s<seed> (a 10,000-step
# schedule), or act:lr<LR>d<N>:s<seed> (stage B: the schedule decays over N steps; pass --steps N, N one of
# 16000, 20000, 24000, 30000, 40000). Resumable: rerun the same command. Extra arguments go to
# pusht_evidence.py (e.g. --every-checkpoint, --heldout-seed 200000, --report-only --out
# benchmarks/results/pusht_converged).
#
#   bash benchmarks/act_search.sh <work> act:lr3e-4:s1000,act:lr1e-3:s1000,act:lr1e-4:s1000 --steps 10000
#   bash benchmarks/act_search.sh <work> act:lr1e-3d24000:s1000 --steps 24000 --every-checkpoint
set -euo pipefail
cd "$(dirname "$0")/.."
work=$1 jobs=$2
shift 2
PY=${PYTHON:-python}
declare -A FLOOR=([1e-4]=1e-6 [3e-4]=3e-6 [1e-3]=1e-5 [3e-3]=3e-5)  # 1% of the peak
opt() {  # peak lr, KL weight, decay steps
  local floor=${FLOOR[$1]}
  echo "--use_policy_training_preset=false --optimizer.type=adamw --optimizer.lr=$1 --optimizer.weight_decay=1e-4" \
    "--optimizer.grad_clip_norm=10 --scheduler.type=cosine_decay_with_warmup --scheduler.num_warmup_steps=500" \
    "--scheduler.num_decay_steps=${3:-10000} --scheduler.peak_lr=$1 --scheduler.decay_lr=$floor --policy.kl_weight=$2"
}
extras=()
for lr in 1e-4 3e-4 1e-3 3e-3; do
  extras+=(--extra "act:lr$lr=$(opt $lr 10)" --extra "act:lr${lr}kl1=$(opt $lr 1)")
  for n in 16000 20000 24000 30000 40000; do extras+=(--extra "act:lr${lr}d$n=$(opt $lr 10 $n)"); done
done
exec "$PY" benchmarks/pusht_evidence.py --work "$work" --save-freq 2000 --parallel 1 --threads 1 --jobs "$jobs" "${extras[@]}" "$@"
