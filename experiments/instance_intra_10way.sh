#!/usr/bin/env bash
# Table II's 10-way 1-shot row: the 5-way-trained Jet runs of experiments/instance_intra.sh
# evaluated on 10-way 1-shot tasks of the 36 meta-test instances (the deployable head takes any
# N; evaluation only). 1,000 tasks, seed 2024, the same for every method.
#
#   bash experiments/instance_intra_10way.sh
#
# Declared in experiments/runs.toml (experiment `instance_intra_10way`), run by experiments/driver.py;
# `python3 experiments/driver.py instance_intra_10way --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py instance_intra_10way
