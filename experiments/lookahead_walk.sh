#!/usr/bin/env bash
# As experiments/lookahead_value.sh (temperature 1.0), but the teacher scores a move by the true
# class's log-probability at the *last* glimpse, the walk continued after the move by the current
# greedy policy (loss.lookahead_horizon = "end-of-walk"), not right after the move's glimpse: the
# first move's value is then the walk's, under the head that classifies final states. Two runs:
# with the paper's REINFORCE (lambda1 = 10) and without it (the policy a pure value regression).
# Each is scored at its validation-chosen and its last checkpoint, greedy and with the largest
# move (the same network, the best fixed move). Resumable.
#
#   bash experiments/lookahead_walk.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-8000}
export RAYON_NUM_THREADS=1
walk=(--set optim.policy=sample --set loss.lookahead=1.0 --set loss.lookahead_fit='"regress"'
  --set loss.lookahead_temperature=1.0 --set loss.lookahead_horizon='"end-of-walk"')
train cat5w1s-walk "$tasks" "${walk[@]}" &
train cat5w1s-walk-value-only "$tasks" "${walk[@]}" --set loss.reinforce=0.0 &
wait
export RAYON_NUM_THREADS=2
for name in cat5w1s-walk cat5w1s-walk-value-only; do
  last_checkpoint "$name"
  for run in "$name" "$name-last"; do
    evaluate "$run"
    evaluate_as "$run-largest-moves" "$run" --policy largest
  done
done
