#!/usr/bin/env bash
# Can the agent tell from what it has seen where the boards stand? The RandomMultiView networks
# of the one- and three-board worlds (board.sh, board3.sh) with their policy heads refitted
# alone (frozen recognizer) to a privileged simulator teacher: each move scored by how much of
# the object its next view shows (`loss.lookahead_horizon = "next-visibility"`, from the
# dataset's recorded visibility; regression, temperature 1.0). Then each greedy policy against
# the largest move on the same network and tasks (paired), with its hidden glimpses.
# Resumable; run after board.sh and board3.sh.
#
#   bash experiments/board_visibility_teacher.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-4000}
# NAME:BASE:DATASET
runs=(board-random-head-visible:board-random:runs/infomr-pca-board.safetensors
  board3-random-head-visible:board3-random:runs/infomr-pca-board3.safetensors)
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
for spec in "${runs[@]}"; do
  IFS=: read -r name base dataset <<< "$spec"
  refit_policy_head "$name" "$tasks" "runs/$base" --set loss.lookahead_horizon='"next-visibility"' \
    --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature=1.0 &
done
versus_largest_after_refits "${runs[@]}"
