#!/usr/bin/env bash
# Table I, 5-way 5-shot (category level, INFOMR, canonical class split): MetaView and the
# baselines trained at 5 shots with the same budget, evaluated on the same 1,000 meta-test tasks;
# then, evaluation only, the 1-shot-trained networks of category_5way1shot.sh and the many-shot
# recognizer of many_shot.sh (its training does not use a support set) on those 5-shot tasks.
# Resumable: rerun after an interruption and every run continues where it stopped.
#
#   bash experiments/category_5way5shot.sh [TASKS]
#
# Writes runs/ (checkpoints, not committed) and experiments/results/*.json (committed).
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
five=(--set data.task.shot=5)
train cat5w5s-metaview "$tasks" "${five[@]}" --set optim.policy=sample \
  & train cat5w5s-random "$tasks" "${five[@]}" --set optim.policy=random & wait
train cat5w5s-largest "$tasks" "${five[@]}" --set optim.policy=largest \
  & train cat5w5s-oneview "$tasks" "${five[@]}" --set optim.policy=random --set model.glimpses=1 & wait
export RAYON_NUM_THREADS=2
for name in metaview random largest oneview; do
  evaluate cat5w5s-$name
done
evaluate_as cat5w5s-metaview-largest-moves cat5w5s-metaview --policy largest
# Evaluation only: networks trained at 1 shot, on the same 5-shot tasks.
for name in metaview random largest oneview; do
  [ -d runs/cat5w1s-$name ] && evaluate_as cat5w1s-$name-at-5shot cat5w1s-$name --shot 5
done
[ -d runs/cat5w1s-manyshot ] && evaluate_as cat5w1s-manyshot-at-5shot cat5w1s-manyshot --shot 5
