#!/usr/bin/env bash
# Accuracy against the number of glimpses T = 1..5, for a network trained at T = 3 (RUN, default
# Table I's MetaView): its learned greedy policy against random moves, on the same 1,000
# meta-test tasks. Evaluation only: the paper trains one network per T.
#
#   bash experiments/glimpses.sh [RUN]
#
# Declared in experiments/runs.toml (experiment `glimpses`), run by experiments/driver.py;
# `python3 experiments/driver.py glimpses --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py glimpses ${1:+--param run="$1"}
