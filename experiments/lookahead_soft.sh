#!/usr/bin/env bash
# As experiments/lookahead.sh (look-ahead imitation + the paper's REINFORCE), with a soft teacher:
# the target is softmax(move score / temperature) over the allowed moves instead of the best move
# alone (loss.lookahead_temperature, nats). Two temperatures, same budget and test tasks.
# Resumable.
#
#   bash experiments/lookahead_soft.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-3000}
export RAYON_NUM_THREADS=1
for temperature in 0.1 1.0; do
  train "cat5w1s-lookahead-soft$temperature" "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
    --set loss.lookahead_temperature="$temperature" &
done
wait
for temperature in 0.1 1.0; do
  evaluate "cat5w1s-lookahead-soft$temperature"
done
