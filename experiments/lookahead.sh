#!/usr/bin/env bash
# Policy collapse, one more fix: the policy also imitates a one-step look-ahead teacher
# (loss.lookahead = lambda3; per query move, the allowed move whose next glimpse gives the true
# class the highest probability under the task's adapted head). Table I's setup otherwise
# (category level, 5-way 1-shot, canonical INFOMR split), with and without the paper's REINFORCE
# term, on the same 1,000 meta-test tasks. Resumable.
#
#   bash experiments/lookahead.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
export RAYON_NUM_THREADS=1
train cat5w1s-lookahead "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 \
  & train cat5w1s-lookahead-only "$tasks" --set optim.policy=sample --set loss.lookahead=1.0 --set loss.reinforce=0.0 \
  & wait
for name in lookahead lookahead-only; do
  evaluate cat5w1s-$name
  evaluate_as cat5w1s-$name-largest-moves cat5w1s-$name --policy largest
done
