#!/usr/bin/env bash
# As experiments/lookahead.sh, but the look-ahead imitation trains only the policy head (on
# detached states, loss.lookahead_shapes_state = false): the recognizer's representation is left
# to the cross-entropy and REINFORCE. Resumable.
#
#   bash experiments/lookahead_head.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead_head`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead_head --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead_head ${1:+--tasks "$1"}
