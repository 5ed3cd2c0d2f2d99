#!/usr/bin/env bash
# The learned greedy policies of Table I's policy experiments against the largest move on the
# same network and the same 1,000 meta-test tasks (seed 2024): `eval --versus largest` reports
# both and the paired per-task difference with its 95% interval, which cancels what the tasks
# share (their difficulty) and so resolves smaller differences than two intervals side by side.
# Needs the runs of category_5way1shot.sh, lookahead_value.sh, lookahead_value_all.sh and
# lookahead_walk.sh.
#
#   bash experiments/paired_versus_largest.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
export RAYON_NUM_THREADS=2
for name in cat5w1s-metaview cat5w1s-value-t1.0 cat5w1s-value-all-last \
  cat5w1s-walk cat5w1s-walk-last cat5w1s-walk-value-only cat5w1s-walk-value-only-last; do
  if [ -d "runs/$name" ]; then
    evaluate_as "$name-vs-largest" "$name" --versus largest
  fi
done
