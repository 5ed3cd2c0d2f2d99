#!/usr/bin/env bash
# Accuracy against the number of glimpses T = 1..5, for a network trained at T = 3 (RUN, default
# Table I's MetaView): its learned greedy policy against random moves, on the same 1,000
# meta-test tasks. Evaluation only: the paper trains one network per T.
#
#   bash experiments/glimpses.sh [RUN]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
run=${1:-cat5w1s-metaview}
for t in 1 2 3 4 5; do
  evaluate_as "$run-T$t" "$run" --glimpses "$t"
  [ "$t" = 1 ] || evaluate_as "$run-T$t-random-moves" "$run" --glimpses "$t" --policy random
done
