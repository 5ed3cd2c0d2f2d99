#!/usr/bin/env bash
# Table I (category level, 5-way 1-shot) on INFOMR with the canonical class split:
# MetaView and the baselines, each trained with the same budget, evaluated on the same
# meta-test tasks. Resumable: rerun after an interruption and every run continues where it stopped.
#
#   bash experiments/category_5way1shot.sh [TASKS]
#
# Writes runs/ (checkpoints, not committed) and experiments/results/*.json (committed).
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train cat5w1s-metaview "$tasks" --set optim.policy=sample & train cat5w1s-random "$tasks" --set optim.policy=random & wait
train cat5w1s-largest "$tasks" --set optim.policy=largest & train cat5w1s-oneview "$tasks" --set optim.policy=random --set model.glimpses=1 & wait
for name in metaview random largest oneview; do
  evaluate cat5w1s-$name
done
# The MetaView network with other move rules, on the same tasks.
evaluate_as cat5w1s-metaview-random-moves cat5w1s-metaview --policy random
evaluate_as cat5w1s-metaview-largest-moves cat5w1s-metaview --policy largest
