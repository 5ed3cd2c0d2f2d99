#!/usr/bin/env bash
# As experiments/lookahead_value.sh (temperature 1.0), but the teacher scores a move by the true
# class's log-probability at the *last* glimpse, the walk continued after the move by the current
# greedy policy (loss.lookahead_horizon = "end-of-walk"), not right after the move's glimpse: the
# first move's value is then the walk's, under the head that classifies final states. Two runs:
# with the paper's REINFORCE (lambda1 = 10) and without it (the policy a pure value regression).
# Each is scored at its validation-chosen and its last checkpoint, greedy and with the largest
# move (the same network, the best fixed move). Resumable.
#
#   bash experiments/lookahead_walk.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead_walk`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead_walk --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead_walk ${1:+--tasks "$1"}
