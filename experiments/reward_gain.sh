#!/usr/bin/env bash
# Policy collapse, one remedy: reward each move with what the rest of the walk adds to the
# log-probability of the true class (loss.reward = "log-prob-gain", a per-step, graded reward with
# a per-step leave-one-out baseline) instead of the paper's 0/1 final reward. Same budget, data,
# split and test tasks as experiments/category_5way1shot.sh. Resumable.
#
#   bash experiments/reward_gain.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
export RAYON_NUM_THREADS=1
train cat5w1s-gain "$tasks" --set optim.policy=sample --set loss.reward='"log-prob-gain"' \
  & train cat5w1s-gain-ent0.03 "$tasks" --set optim.policy=sample --set loss.reward='"log-prob-gain"' --set loss.entropy=0.03 \
  & wait
evaluate cat5w1s-gain
evaluate cat5w1s-gain-ent0.03
