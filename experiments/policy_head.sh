#!/usr/bin/env bash
# The value policy on a fixed recognizer: the policy head of the value-regression network
# (lookahead_value.sh, temperature 1.0, its validation-chosen checkpoint) refitted alone
# (optim.objective = "policy-head"; every other weight and the BatchNorm statistics frozen, so
# the teacher's scores stay put while the head learns) to the end-of-walk look-ahead teacher,
# at exploration temperatures 1.0 and 0.3, and to the next-glimpse teacher at 1.0. The recognizer is the same as the base network's, so
# the largest move scores what it scores there; each run's greedy policy is compared with it on
# the same tasks (paired). Resumable.
#
#   bash experiments/policy_head.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `policy_head`), run by experiments/driver.py;
# `python3 experiments/driver.py policy_head --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py policy_head ${1:+--tasks "$1"}
