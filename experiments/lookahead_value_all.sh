#!/usr/bin/env bash
# As experiments/lookahead_value.sh at temperature 1.0, with the teacher scoring all 25 queries of
# each task instead of 5 (loss.lookahead_objects = 25): five times the regression targets for the
# one-step move values, at about twice the cost per task. Scored at the validation-chosen and the
# last checkpoint, greedy and with the largest move. Resumable.
#
#   bash experiments/lookahead_value_all.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead_value_all`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead_value_all --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead_value_all ${1:+--tasks "$1"}
