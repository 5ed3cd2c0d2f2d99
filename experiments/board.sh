#!/usr/bin/env bash
# A world where views differ in what they reveal: Table I's setup (category level, 5-way 1-shot,
# INFOMR, canonical split, T = 3) with a board beside every object (`metaview-sim render
# --occluder-seed 1`: a 3.6 x 3.6 board 1.1 object radii from the centre, facing the object from a
# direction uniform on the sphere, hiding it from about a fifth of the views). MetaView
# (REINFORCE) and the value-regression policy (the one-step look-ahead teacher's move scores
# regressed, temperature 1.0, + REINFORCE, as experiments/lookahead_value.sh) against the fixed
# walks on their own networks and the same tasks, LargestMultiView, RandomMultiView and
# RandomOneView trained on the same data, and the value network at T = 1..5.
# Resumable.
#
#   bash experiments/board.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 1
tasks=${1:-6000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train board-metaview "$tasks" --set optim.policy=sample & train board-largest "$tasks" --set optim.policy=largest & wait
# The random-move baselines at 5,000 tasks (run after the others, for time).
train board-random 5000 --set optim.policy=random & train board-oneview 5000 --set optim.policy=random --set model.glimpses=1 & wait
export RAYON_NUM_THREADS=2
train board-value "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
  --set loss.lookahead_fit='"regress"' --set loss.lookahead_temperature=1.0
for name in board-largest board-random board-oneview; do
  evaluate "$name"
done
evaluate_as board-random-largest-moves board-random --policy largest
for name in board-metaview board-value; do
  evaluate_as "$name-vs-largest" "$name" --versus largest
  evaluate_as "$name-walk-ceiling" "$name" --policy largest --walk-ceiling
done
target/release/metaview-train trajectories --checkpoint runs/board-value --objects 5 \
  --out docs/images/trajectories-board-value.png
bash experiments/glimpses.sh board-value
