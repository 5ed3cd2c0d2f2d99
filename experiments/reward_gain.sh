#!/usr/bin/env bash
# Policy collapse, one remedy: reward each move with what the rest of the walk adds to the
# log-probability of the true class (loss.reward = "log-prob-gain", a per-step, graded reward with
# a per-step leave-one-out baseline) instead of the paper's 0/1 final reward. Same budget, data,
# split and test tasks as experiments/category_5way1shot.sh. Resumable.
#
#   bash experiments/reward_gain.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `reward_gain`), run by experiments/driver.py;
# `python3 experiments/driver.py reward_gain --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py reward_gain ${1:+--tasks "$1"}
