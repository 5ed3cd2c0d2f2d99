#!/usr/bin/env bash
# Policy collapse, one more fix: the policy also imitates a one-step look-ahead teacher
# (loss.lookahead = lambda3; per query move, the allowed move whose next glimpse gives the true
# class the highest probability under the task's adapted head). Table I's setup otherwise
# (category level, 5-way 1-shot, canonical INFOMR split), with and without the paper's REINFORCE
# term, on the same 1,000 meta-test tasks. Resumable.
#
#   bash experiments/lookahead.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead ${1:+--tasks "$1"}
