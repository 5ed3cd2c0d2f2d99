#!/usr/bin/env bash
# The fine-tuned many-shot active recognizer (LookAhead-style baseline): the same network and
# budget, trained with REINFORCE + entropy to classify every object of each training task among
# all meta-training labels (optim.objective = "many-shot"); at test time its last layer is
# replaced by a fresh one fine-tuned on the task's support (iterations and rate tuned on 200
# meta-validation tasks by `metaview-train eval`). Table I (category, canonical INFOMR split,
# 10,000 tasks by default) and Table II (intra-instance, Jet, half the budget). Resumable.
#
#   bash experiments/many_shot.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-10000}
export RAYON_NUM_THREADS=1
intra=(--set data.task.mode='"intra-instance"' --set data.intra_class=Jet)
train cat5w1s-manyshot "$tasks" --set optim.policy=sample --set optim.objective='"many-shot"' \
  & train intra5w1s-jet-manyshot "$((tasks / 2))" "${intra[@]}" --set optim.policy=sample --set optim.objective='"many-shot"' \
  & wait
evaluate cat5w1s-manyshot
evaluate intra5w1s-jet-manyshot
