#!/usr/bin/env bash
# What walk choice could give a trained recognizer: every walk of every meta-test query scored
# (25 x 25 move sequences at T = 3; support objects walked by the largest move), against the
# largest-move walk. Networks: Table I's MetaView (category_5way1shot.sh) and the value-regression
# network (lookahead_value.sh, temperature 1.0), retrained here if absent; the value network's
# greedy policy is also compared with the largest move (paired), as in docs/RESULTS.md. Resumable.
#
#   bash experiments/walk_ceiling.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `walk_ceiling`), run by experiments/driver.py;
# `python3 experiments/driver.py walk_ceiling --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py walk_ceiling ${1:+--tasks "$1"}
