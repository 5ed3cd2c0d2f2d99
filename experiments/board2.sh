#!/usr/bin/env bash
# Between board.sh and board3.sh: two boards beside every object (`metaview-sim render
# --occluder-seed 1 --occluder-count 2`). A RandomMultiView network, and every walk scored on it
# with the hidden glimpses of each rule, to see how much avoiding the boards could give as the
# clutter grows. Resumable.
#
#   bash experiments/board2.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `board2`), run by experiments/driver.py;
# `python3 experiments/driver.py board2 --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board2 ${1:+--tasks "$1"}
