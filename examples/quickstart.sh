#!/usr/bin/env bash
# Offline quick start on a fresh machine: install into .venv, build a small local dataset, train COT
# with lerobot-train for 100 steps (small network, CPU), then evaluate the checkpoint with
# lerobot-eval on gym-pusht at 1 and 2 network evaluations per chunk.
#
# The synthetic dataset only exercises the pipeline (it is not Push-T's task); with the Hub reachable,
# train on the real demonstrations instead: --dataset.repo_id=lerobot/pusht (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-100}
WORK=${WORK:-outputs/quickstart}

if [ ! -x .venv/bin/lerobot-train ]; then
  PY=$(command -v python3.12 || ls "$HOME"/.pyenv/versions/3.12*/bin/python3.12 | head -n 1)
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e .
fi
export PATH="$PWD/.venv/bin:$PATH" HF_HUB_OFFLINE=1 HF_LEROBOT_HOME="$PWD/$WORK/home"
rm -rf "$WORK"
python -m lerobot_cot.synthetic "$WORK/dataset" --episodes 8 --episode-len 40 --image-size 96

lerobot-train --policy.type=cot --dataset.repo_id=local/synthetic_pusht --dataset.root="$WORK/dataset" \
  --policy.device=cpu --policy.push_to_hub=false --wandb.enable=false --num_workers=0 \
  --policy.down_dims='[32,64]' --policy.kernel_size=3 --policy.n_groups=8 --policy.time_embed_dim=32 \
  --policy.spatial_softmax_num_keypoints=16 --policy.pca_components=16 --policy.num_clusters=8 \
  --policy.scheduler_warmup_steps=50 --steps="$STEPS" --batch_size=16 --save_freq="$STEPS" --log_freq=25 \
  --output_dir="$WORK/train"

for nfe in "euler 1" "midpoint 2"; do
  set -- $nfe
  lerobot-eval --policy.path="$WORK/train/checkpoints/last/pretrained_model" --env.type=pusht \
    --env.observation_height=96 --env.observation_width=96 --env.episode_length=100 \
    --eval.n_episodes=2 --eval.batch_size=2 --eval.use_async_envs=false --policy.device=cpu \
    --policy.solver="$1" --policy.num_inference_steps="$2" --output_dir="$WORK/eval_$1_$2" 2>&1 |
    grep -E "Overall Aggregated Metrics" -A1 || true
done
echo "checkpoint: $WORK/train/checkpoints/last/pretrained_model"
