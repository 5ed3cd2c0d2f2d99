#!/usr/bin/env bash
# Table II (intra-category instance level): the instances of one large INFOMR class (Jet, 143
# meshes) are the labels; the run folder's instances.json cuts them into disjoint meta-train /
# meta-val / meta-test instances. 5-way 1-shot, queries are the same instances from other start
# views. MetaView against RandomMultiView, LargestMultiView and RandomOneView, same budget and
# test tasks. Resumable.
#
#   bash experiments/instance_intra.sh [TASKS]
#
# Declared in experiments/runs.toml (experiment `instance_intra`), run by experiments/driver.py;
# `python3 experiments/driver.py instance_intra --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py instance_intra ${1:+--tasks "$1"}
