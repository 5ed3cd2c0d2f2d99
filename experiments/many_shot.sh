#!/usr/bin/env bash
# The fine-tuned many-shot active recognizer (LookAhead-style baseline): the same network and
# budget, trained with REINFORCE + entropy to classify every object of each training task among
# all meta-training labels (optim.objective = "many-shot"); at test time its last layer is
# replaced by a fresh one fine-tuned on the task's support (iterations and rate tuned on 200
# meta-validation tasks by `metaview-train eval`). Table I (category, canonical INFOMR split,
# 10,000 tasks by default) and Table II (intra-instance, Jet, half the budget). Resumable.
#
#   bash experiments/many_shot.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `many_shot`), run by experiments/driver.py;
# `python3 experiments/driver.py many_shot --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py many_shot ${1:+--tasks "$1"}
