#!/usr/bin/env bash
# The board world of experiments/board.sh with the value-regression policy (the one-step
# look-ahead teacher's move scores regressed, temperature 1.0, + REINFORCE; as
# experiments/lookahead_value.sh on the plain meshes): does a teacher that sees the next view
# teach the policy to look past the board? Its greedy policy against the fixed walks on the same
# network and tasks. Resumable.
#
#   bash experiments/board_value.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
dataset=runs/infomr-pca-board.safetensors
[ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca \
  --occluder-seed 1 --out "$dataset"
tasks=${1:-6000}
train board-value "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
  --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature=1.0
evaluate_as board-value-vs-largest board-value --versus largest
evaluate_as board-value-walk-ceiling board-value --policy largest --walk-ceiling
