#!/usr/bin/env bash
# Table III (inter-category instance level): each task picks one class, its instances are the
# labels; meta-train / meta-val / meta-test classes are the canonical INFOMR split (disjoint).
# 5-way 1-shot, queries are the same instances from other start views. MetaView with the
# entropy weight lambda2 swept over 0.01 / 0.005 / 0.003 / 0.001, against RandomMultiView and
# LargestMultiView; same
# budget and test tasks. Resumable.
#
#   bash experiments/instance_inter.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `instance_inter`), run by experiments/driver.py;
# `python3 experiments/driver.py instance_inter --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py instance_inter ${1:+--tasks "$1"}
