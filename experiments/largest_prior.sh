#!/usr/bin/env bash
# Why does the largest move beat the value policy on its own network? Two evaluation-only
# studies of the value-regression networks (lookahead_value.sh, lookahead_walk.sh):
# 1. Support and query walks made by different policies (`eval --support-policy`): if mixed
#    walks score below both pure ones, part of the largest move's edge is that every object,
#    support and query, walks the same way.
# 2. A prior towards the largest move (`eval --largest-move-prior NATS`): greedy on the policy's
#    log-probabilities plus NATS on the largest move, so that the policy leaves the fixed walk
#    only where it rates another move that much higher. The prior is chosen on meta-validation
#    (1,000 tasks, paired against the largest move), then scored once on meta-test.
# 3. The greedy policy against the largest move on meta-training tasks (the classes and objects
#    it was trained on, seed 2024's tasks) and on meta-validation (prior 0): does it pick better
#    views where it learned, and does that carry over to unseen classes?
#
#   bash experiments/largest_prior.sh [PRIOR_FOR_TEST]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
export RAYON_NUM_THREADS=2
nets=(cat5w1s-value-t1.0 cat5w1s-walk)
if [ $# -eq 0 ]; then
  for net in "${nets[@]}"; do
    evaluate_as "$net-support-largest-query-greedy" "$net" --support-policy largest
    evaluate_as "$net-support-greedy-query-largest" "$net" --policy largest --support-policy greedy
    evaluate_as "$net-train-vs-largest" "$net" --part meta-train --versus largest
    for prior in 0 0.1 0.25 0.5 1 2; do
      evaluate_as "$net-prior$prior-val-vs-largest" "$net" --part meta-val --largest-move-prior "$prior" \
        --versus largest
    done
  done
else
  for net in "${nets[@]}"; do
    evaluate_as "$net-prior$1-vs-largest" "$net" --largest-move-prior "$1" --versus largest
  done
fi
