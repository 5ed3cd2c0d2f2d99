#!/usr/bin/env bash
# Table II's setup (intra-category instance level, INFOMR Jet, 5-way 1-shot) with the
# value-regression policy of experiments/lookahead_value.sh (temperature 1.0), scored at the
# validation-chosen and last checkpoints, greedy and with the largest move; and, as a control,
# RandomMultiView's network (instance_intra.sh) with the largest move. Resumable.
#
#   bash experiments/instance_intra_value.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1
name=intra5w1s-jet-value
train "$name" "$tasks" --set data.task.mode='"intra-instance"' --set data.intra_class=Jet \
  --set optim.policy=sample --set loss.lookahead=1.0 --set loss.lookahead_fit='"regress"' \
  --set loss.lookahead_temperature=1.0
last_checkpoint "$name"
for run in "$name" "$name-last"; do
  evaluate "$run"
  evaluate_as "$run-largest-moves" "$run" --policy largest
done
evaluate_as intra5w1s-jet-random-largest-moves intra5w1s-jet-random --policy largest
