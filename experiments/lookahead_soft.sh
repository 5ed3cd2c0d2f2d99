#!/usr/bin/env bash
# As experiments/lookahead.sh (look-ahead imitation + the paper's REINFORCE), with a soft teacher:
# the target is softmax(move score / temperature) over the allowed moves instead of the best move
# alone (loss.lookahead_temperature, nats). Two temperatures, same budget and test tasks.
# Resumable.
#
#   bash experiments/lookahead_soft.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `lookahead_soft`), run by experiments/driver.py;
# `python3 experiments/driver.py lookahead_soft --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py lookahead_soft ${1:+--tasks "$1"}
