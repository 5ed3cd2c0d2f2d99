#!/usr/bin/env bash
# As experiments/lookahead_value.sh at temperature 1.0, with the teacher scoring all 25 queries of
# each task instead of 5 (loss.lookahead_objects = 25): five times the regression targets for the
# one-step move values, at about twice the cost per task. Scored at the validation-chosen and the
# last checkpoint, greedy and with the largest move. Resumable.
#
#   bash experiments/lookahead_value_all.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1
name=cat5w1s-value-all
train "$name" "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 --set loss.lookahead_fit='"regress"' \
  --set loss.lookahead_temperature=1.0 --set loss.lookahead_objects=25
export RAYON_NUM_THREADS=2
last_checkpoint "$name"
for run in "$name" "$name-last"; do
  evaluate "$run"
  evaluate_as "$run-largest-moves" "$run" --policy largest
done
