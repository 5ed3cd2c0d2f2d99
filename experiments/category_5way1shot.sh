#!/usr/bin/env bash
# Table I (category level, 5-way 1-shot) on INFOMR with the canonical class split:
# MetaView and the baselines, each trained with the same budget, evaluated on the same
# meta-test tasks. Resumable: rerun after an interruption and every run continues where it stopped.
#
#   bash experiments/category_5way1shot.sh [TASKS]
#
# Writes runs/ (checkpoints, not committed) and experiments/results/*.json (committed).
#
# Declared in experiments/runs.toml (experiment `category_5way1shot`), run by experiments/driver.py;
# `python3 experiments/driver.py category_5way1shot --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py category_5way1shot ${1:+--tasks "$1"}
