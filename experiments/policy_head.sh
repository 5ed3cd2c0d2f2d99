#!/usr/bin/env bash
# The value policy on a fixed recognizer: the policy head of the value-regression network
# (lookahead_value.sh, temperature 1.0, its validation-chosen checkpoint) refitted alone
# (optim.objective = "policy-head"; every other weight and the BatchNorm statistics frozen, so
# the teacher's scores stay put while the head learns) to the end-of-walk look-ahead teacher,
# at exploration temperatures 1.0 and 0.3, and to the next-glimpse teacher at 1.0. The recognizer is the same as the base network's, so
# the largest move scores what it scores there; each run's greedy policy is compared with it on
# the same tasks (paired). Resumable.
#
#   bash experiments/policy_head.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
base=runs/cat5w1s-value-t1.0
# NAME:TEMPERATURE:HORIZON; the next-glimpse run asks whether the one-step scores are any more
# predictable than the end-of-walk ones.
runs=(cat5w1s-value-head-t1.0:1.0:end-of-walk cat5w1s-value-head-t0.3:0.3:end-of-walk
  cat5w1s-value-head-next:1.0:next-glimpse)
export RAYON_NUM_THREADS=1
for spec in "${runs[@]}"; do
  IFS=: read -r name temperature horizon <<< "$spec"
  refit_policy_head "$name" "$tasks" "$base" --set loss.lookahead_fit='"regress"' \
    --set loss.lookahead_temperature="$temperature" --set loss.lookahead_horizon="\"$horizon\"" &
done
versus_largest_after_refits "${runs[@]}"
