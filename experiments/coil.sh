#!/usr/bin/env bash
# Instance level on real photographs: COIL-20's 20 objects (72 turntable photos each) on a
# 1 x 12 grid (every 30 degrees), one class whose instances are the labels: 5 meta-test,
# 5 meta-validation and 10 meta-train objects. 5-way 1-shot, T = 3, queries are the same objects
# from other start views; MetaView and the three view-selection baselines, same budget and test
# tasks. Resumable.
#
#   bash experiments/coil.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `coil`), run by experiments/driver.py;
# `python3 experiments/driver.py coil --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py coil ${1:+--tasks "$1"}
