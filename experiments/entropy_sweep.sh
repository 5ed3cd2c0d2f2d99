#!/usr/bin/env bash
# Does a larger entropy weight lambda2 keep the learned policy from collapsing onto one move?
# MetaView, category 5-way 1-shot on INFOMR (canonical split), lambda2 in {0.05, 0.3}; compare
# with lambda2 = 0.003 in experiments/category_5way1shot.sh. Resumable.
#
#   bash experiments/entropy_sweep.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `entropy_sweep`), run by experiments/driver.py;
# `python3 experiments/driver.py entropy_sweep --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py entropy_sweep ${1:+--tasks "$1"}
