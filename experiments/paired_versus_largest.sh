#!/usr/bin/env bash
# The learned greedy policies of Table I's policy experiments against the largest move on the
# same network and the same 1,000 meta-test tasks (seed 2024): `eval --versus largest` reports
# both and the paired per-task difference with its 95% interval, which cancels what the tasks
# share (their difficulty) and so resolves smaller differences than two intervals side by side.
# Needs the runs of category_5way1shot.sh, lookahead_value.sh, lookahead_value_all.sh and
# lookahead_walk.sh.
#
#   bash experiments/paired_versus_largest.sh
#
# Declared in experiments/runs.toml (experiment `paired_versus_largest`), run by experiments/driver.py;
# `python3 experiments/driver.py paired_versus_largest --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py paired_versus_largest
