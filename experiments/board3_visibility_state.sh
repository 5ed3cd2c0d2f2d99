#!/usr/bin/env bash
# The visibility teacher shaping the recognizer too: MetaView meta-trained from scratch in the
# three-board world (board3.sh) with the privileged next-visibility teacher's regression as the
# policy's whole training signal (no REINFORCE), its gradient reaching the encoder and the
# recurrent cell (`loss.lookahead_shapes_state`, the default), so the state may learn where the
# boards stand. Its greedy policy against the largest move on the same network (paired).
# Resumable.
#
#   bash experiments/board3_visibility_state.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 3
tasks=${1:-5000}
train board3-visible "$tasks" --set optim.policy=sample --set loss.reinforce=0.0 --set loss.lookahead=1.0 \
  --set loss.lookahead_horizon='"next-visibility"' --set loss.lookahead_fit='"regress"' \
  --set loss.lookahead_temperature=1.0
versus_largest_at_best_and_last board3-visible
# Every walk scored on the same network, and LargestMultiView trained in the same world.
[ -f experiments/results/board3-visible-walk-ceiling.json ] ||
  evaluate_as board3-visible-walk-ceiling board3-visible --policy largest --walk-ceiling
train board3-largest "$tasks" --set optim.policy=largest
[ -f experiments/results/board3-largest.json ] || evaluate board3-largest
