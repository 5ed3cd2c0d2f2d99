#!/usr/bin/env bash
# The value policy on a fixed recognizer in the board world: the best board-world recognizer
# (board.sh's RandomMultiView network, trained on random walks, so any walk is one it knows)
# with its policy head refitted alone (optim.objective = "policy-head"; every other weight and
# the BatchNorm statistics frozen) to the look-ahead teacher's move scores (regression,
# temperature 1.0), at the end-of-walk and the next-glimpse horizon. If a fifth of the views are
# worthless and the recognizer stays put, can a head on the recurrent state tell which moves
# lead to them? Each run's greedy policy against the largest move on the same network and tasks
# (paired), and every walk scored. Resumable; run after board.sh.
#
#   bash experiments/board_policy_head.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 1
tasks=${1:-4000}
base=runs/board-random
runs=(board-random-head-end:end-of-walk board-random-head-next:next-glimpse)
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
for spec in "${runs[@]}"; do
  IFS=: read -r name horizon <<< "$spec"
  refit_policy_head "$name" "$tasks" "$base" --set loss.lookahead_fit='"regress"' \
    --set loss.lookahead_temperature=1.0 --set loss.lookahead_horizon="\"$horizon\"" &
done
versus_largest_after_refits "${runs[@]}"
