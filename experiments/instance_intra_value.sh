#!/usr/bin/env bash
# Table II's setup (intra-category instance level, INFOMR Jet, 5-way 1-shot) with the
# value-regression policy of experiments/lookahead_value.sh (temperature 1.0), scored at the
# validation-chosen and last checkpoints, greedy and with the largest move; and, as a control,
# RandomMultiView's network (instance_intra.sh) with the largest move. Resumable.
#
#   bash experiments/instance_intra_value.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `instance_intra_value`), run by experiments/driver.py;
# `python3 experiments/driver.py instance_intra_value --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py instance_intra_value ${1:+--tasks "$1"}
