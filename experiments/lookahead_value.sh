#!/usr/bin/env bash
# As experiments/lookahead_soft.sh (look-ahead teacher + the paper's REINFORCE), but the policy
# regresses the teacher's move scores instead of imitating a target distribution
# (loss.lookahead_fit = "regress"): its logits become a one-step value of every move, greedy at
# test, Boltzmann exploration at the temperature in training (1.0: broad; 0.1: near-greedy, so
# that the recognizer trains on walks like the deployed ones). Each run is scored at its
# validation-chosen and at its last checkpoint, greedy and with the largest move; then
# RandomMultiView's network with the largest move, and the temperature-1.0 network on 5-shot
# tasks. Resumable.
#
#   bash experiments/lookahead_value.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-8000}
export RAYON_NUM_THREADS=1
for temperature in 1.0 0.1; do
  train "cat5w1s-value-t$temperature" "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
    --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature="$temperature" &
done
wait
export RAYON_NUM_THREADS=2
for temperature in 1.0 0.1; do
  name=cat5w1s-value-t$temperature
  last_checkpoint "$name"
  for run in "$name" "$name-last"; do
    evaluate "$run"
    evaluate_as "$run-largest-moves" "$run" --policy largest
  done
done
# Control: RandomMultiView's network (category_5way1shot.sh) with the largest move.
evaluate_as cat5w1s-random-largest-moves cat5w1s-random --policy largest
# The temperature-1.0 network (trained at 1 shot) on Table I's 5-shot tasks, evaluation only.
evaluate_as cat5w1s-value-t1.0-at-5shot cat5w1s-value-t1.0 --shot 5
evaluate_as cat5w1s-value-t1.0-largest-moves-at-5shot cat5w1s-value-t1.0 --shot 5 --policy largest
