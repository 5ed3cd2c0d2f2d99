#!/usr/bin/env bash
# Does the data as it comes hold views worth choosing? The INFOMR meshes rendered in their own,
# arbitrary poses (no principal-axes alignment), Table I's split, task shape and test tasks:
# RandomMultiView's network (random walks in training, so its recognizer favours no walk) with
# every walk scored (the walk ceiling, support objects walked by the largest move), to compare the
# label-free rules (most confident walk, per start elevation, vote over every walk) with the best
# fixed walk, as "What walk choice could give" does for the aligned renders. Resumable.
#
#   bash experiments/unaligned.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `unaligned`), run by experiments/driver.py;
# `python3 experiments/driver.py unaligned --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py unaligned ${1:+--tasks "$1"}
