#!/usr/bin/env bash
# As experiments/lookahead.sh, but the look-ahead imitation trains only the policy head (on
# detached states, loss.lookahead_shapes_state = false): the recognizer's representation is left
# to the cross-entropy and REINFORCE. Resumable.
#
#   bash experiments/lookahead_head.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1
train cat5w1s-lookahead-head "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
  --set loss.lookahead_shapes_state=false
evaluate cat5w1s-lookahead-head
evaluate_as cat5w1s-lookahead-head-largest-moves cat5w1s-lookahead-head --policy largest
