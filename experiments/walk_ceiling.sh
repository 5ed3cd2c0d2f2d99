#!/usr/bin/env bash
# What walk choice could give a trained recognizer: every walk of every meta-test query scored
# (25 x 25 move sequences at T = 3; support objects walked by the largest move), against the
# largest-move walk. Networks: Table I's MetaView (category_5way1shot.sh) and the value-regression
# network (lookahead_value.sh, temperature 1.0), retrained here if absent; the value network's
# greedy policy is also compared with the largest move (paired), as in docs/RESULTS.md. Resumable.
#
#   bash experiments/walk_ceiling.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train cat5w1s-metaview "$tasks" --set optim.policy=sample &
train cat5w1s-value-t1.0 8000 --set optim.policy=sample --set loss.lookahead=1.0 \
  --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature=1.0 &
wait
export RAYON_NUM_THREADS=2
for name in cat5w1s-metaview cat5w1s-value-t1.0; do
  evaluate_as "$name-walk-ceiling" "$name" --policy largest --walk-ceiling
done
evaluate_as cat5w1s-value-t1.0-vs-largest-rerun cat5w1s-value-t1.0 --versus largest
