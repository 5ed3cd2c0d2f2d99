#!/usr/bin/env bash
# A world where most views are worthless: Table I's setup with three boards beside every object
# (`metaview-sim render --occluder-seed 1 --occluder-count 3`, each as in board.sh; 59 % of
# the views show less than half of their object). RandomMultiView (a recognizer that knows
# every walk) and MetaView (REINFORCE), then the RandomMultiView network's policy head refitted
# alone to the end-of-walk look-ahead teacher, by regression (temperature 1.0) and by imitation
# of its best move; every walk scored on the RandomMultiView network, with the hidden glimpses
# of each rule and a walk that avoids the boards as well as any can. Resumable. (In the recorded
# run MetaView was stopped at 3,000 tasks: at chance, its policy collapsed from 2,000 on.)
#
#   bash experiments/board3.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 3
tasks=${1:-5000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train board3-random "$tasks" --set optim.policy=random & train board3-metaview "$tasks" --set optim.policy=sample & wait
end_of_walk=(--set loss.lookahead_horizon='"end-of-walk"')
refit_policy_head board3-random-head-regress 4000 runs/board3-random "${end_of_walk[@]}" \
  --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature=1.0 &
refit_policy_head board3-random-head-imitate 4000 runs/board3-random "${end_of_walk[@]}" \
  --set loss.lookahead_fit='"imitate"' --set loss.lookahead_temperature=0.0 &
wait
export RAYON_NUM_THREADS=2
[ -f experiments/results/board3-random-walk-ceiling.json ] ||
  evaluate_as board3-random-walk-ceiling board3-random --policy largest --walk-ceiling
[ -f experiments/results/board3-random.json ] || evaluate board3-random
for name in board3-random-head-regress board3-random-head-imitate board3-metaview; do
  versus_largest_at_best_and_last "$name"
done
