#!/usr/bin/env bash
# The deployable variant (heads only) against the paper's variant (MAML on every weight, one
# first-order step on the support's per-object loss, a meta-learned fixed 5-way head), Table I's
# setup (category level, 5-way 1-shot, canonical INFOMR split), after the evaluation fix (the
# variant evaluates on batch statistics, as it trains; trainer/tests/training.rs,
# all_parameter_variant_evaluates_as_it_trains). Inner rates 0.1 and 0.5, validated every 300
# tasks. Resumable: `bash experiments/paper_variant.sh 6000` trains the runs on to 6,000 tasks.
# (The runs cat5w1s-paper-lr0.001 / -lr0.1 of experiments/results/ are from before the fix.)
#
#   bash experiments/paper_variant.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `paper_variant`), run by experiments/driver.py;
# `python3 experiments/driver.py paper_variant --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py paper_variant ${1:+--tasks "$1"}
