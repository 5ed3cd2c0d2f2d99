#!/usr/bin/env bash
# Can the agent tell from what it has seen where the boards stand? The RandomMultiView networks
# of the one- and three-board worlds (board.sh, board3.sh) with their policy heads refitted
# alone (frozen recognizer) to a privileged simulator teacher: each move scored by how much of
# the object its next view shows (`loss.lookahead_horizon = "next-visibility"`, from the
# dataset's recorded visibility; regression, temperature 1.0). Then each greedy policy against
# the largest move on the same network and tasks (paired), with its hidden glimpses.
# Resumable; run after board.sh and board3.sh.
#
#   bash experiments/board_visibility_teacher.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `board_visibility_teacher`), run by experiments/driver.py;
# `python3 experiments/driver.py board_visibility_teacher --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board_visibility_teacher ${1:+--tasks "$1"}
