#!/usr/bin/env bash
# Why does the largest move beat the value policy on its own network? Two evaluation-only
# studies of the value-regression networks (lookahead_value.sh, lookahead_walk.sh):
# 1. Support and query walks made by different policies (`eval --support-policy`): if mixed
#    walks score below both pure ones, part of the largest move's edge is that every object,
#    support and query, walks the same way.
# 2. A prior towards the largest move (`eval --largest-move-prior NATS`): greedy on the policy's
#    log-probabilities plus NATS on the largest move, so that the policy leaves the fixed walk
#    only where it rates another move that much higher. The prior is chosen on meta-validation
#    (1,000 tasks, paired against the largest move), then scored once on meta-test.
# 3. The greedy policy against the largest move on meta-training tasks (the classes and objects
#    it was trained on, seed 2024's tasks) and on meta-validation (prior 0): does it pick better
#    views where it learned, and does that carry over to unseen classes?
#
#   bash experiments/largest_prior.sh [PRIOR_FOR_TEST]
#
# Declared in experiments/runs.toml (experiment `largest_prior`), run by experiments/driver.py;
# `python3 experiments/driver.py largest_prior --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py largest_prior ${1:+--param prior="$1"}
