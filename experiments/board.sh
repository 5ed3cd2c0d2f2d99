#!/usr/bin/env bash
# A world where views differ in what they reveal: Table I's setup (category level, 5-way 1-shot,
# INFOMR, canonical split, T = 3) with a board beside every object (`metaview-sim render
# --occluder-seed 1`: a 3.6 x 3.6 board 1.1 object radii from the centre, facing the object from a
# direction uniform on the sphere, hiding it from about a fifth of the views). MetaView
# (REINFORCE) and the value-regression policy (the one-step look-ahead teacher's move scores
# regressed, temperature 1.0, + REINFORCE, as experiments/lookahead_value.sh) against the fixed
# walks on their own networks and the same tasks, LargestMultiView, RandomMultiView and
# RandomOneView trained on the same data, and the value network at T = 1..5.
# Resumable.
#
#   bash experiments/board.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `board`), run by experiments/driver.py;
# `python3 experiments/driver.py board --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py board ${1:+--tasks "$1"}
