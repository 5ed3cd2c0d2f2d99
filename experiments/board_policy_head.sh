#!/usr/bin/env bash
# The value policy on a fixed recognizer in the board world: the best board-world recognizer
# (board.sh's RandomMultiView network, trained on random walks, so any walk is one it knows)
# with its policy head refitted alone (optim.objective = "policy-head"; every other weight and
# the BatchNorm statistics frozen) to the look-ahead teacher's move scores (regression,
# temperature 1.0), at the end-of-walk and the next-glimpse horizon. If a fifth of the views are
# worthless and the recognizer stays put, can a head on the recurrent state tell which moves
# lead to them? Each run's greedy policy against the largest move on the same network and tasks
# (paired), and every walk scored. Resumable; run after board.sh.
#
#   bash experiments/board_policy_head.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `board_policy_head`), run by experiments/driver.py;
# `python3 experiments/driver.py board_policy_head --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board_policy_head ${1:+--tasks "$1"}
