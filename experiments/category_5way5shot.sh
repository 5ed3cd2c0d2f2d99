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
#
# Declared in experiments/runs.toml (experiment `category_5way5shot`), run by experiments/driver.py;
# `python3 experiments/driver.py category_5way5shot --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py category_5way5shot ${1:+--tasks "$1"}
