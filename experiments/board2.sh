#!/usr/bin/env bash
# Between board.sh and board3.sh: two boards beside every object (`metaview-sim render
# --occluder-seed 1 --occluder-count 2`). A RandomMultiView network, and every walk scored on it
# with the hidden glimpses of each rule, to see how much avoiding the boards could give as the
# clutter grows. Resumable.
#
#   bash experiments/board2.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
board_world 2
tasks=${1:-5000}
RAYON_NUM_THREADS=1 train board2-random "$tasks" --set optim.policy=random
[ -f experiments/results/board2-random-walk-ceiling.json ] ||
  evaluate_as board2-random-walk-ceiling board2-random --policy largest --walk-ceiling
[ -f experiments/results/board2-random.json ] || evaluate board2-random
