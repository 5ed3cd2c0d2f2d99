#!/usr/bin/env bash
# Over-fitting, augmented renders: Table I's MetaView and fine-tuned many-shot runs (5-way 1-shot,
# 10,000 tasks) trained with 3 jittered copies of every meta-training mesh (render --augment 3;
# validation and test classes plain), against the same runs without them.
#
#   bash experiments/augmentation.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `augmentation`), run by experiments/driver.py;
# `python3 experiments/driver.py augmentation --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py augmentation ${1:+--tasks "$1"}
