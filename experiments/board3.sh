#!/usr/bin/env bash
# A world where most views are worthless: Table I's setup with three boards beside every object
# (`metaview-sim render --occluder-seed 1 --occluder-count 3`, each as in board.sh; 59 % of
# the views show less than half of their object). RandomMultiView (a recognizer that knows
# every walk) and MetaView (REINFORCE), then the RandomMultiView network's policy head refitted
# alone to the end-of-walk look-ahead teacher, by regression (temperature 1.0) and by imitation
# of its best move; every walk scored on the RandomMultiView network, with the hidden glimpses
# of each rule and a walk that avoids the boards as well as any can. Resumable. (In the recorded
# run MetaView was stopped at 3,000 tasks: at chance, its policy collapsed from 2,000 on.)
#
#   bash experiments/board3.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `board3`), run by experiments/driver.py;
# `python3 experiments/driver.py board3 --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board3 ${1:+--tasks "$1"}
