#!/usr/bin/env bash
# MetaView started from the many-shot recognizer's weights (pre-training on all meta-training
# classes, then the paper's meta-training: the deployable variant, REINFORCE + entropy), Table I's
# setup. INIT is a many-shot run folder (default: runs/cat5w1s-manyshot-at9000, a copy of
# runs/cat5w1s-manyshot's best checkpoint at 9,000 tasks). Resumable.
#
#   bash experiments/pretrained.sh [TASKS] [INIT]
#
# Declared in experiments/runs.toml (experiment `pretrained`), run by experiments/driver.py;
# `python3 experiments/driver.py pretrained --dry-run` prints the commands.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 experiments/driver.py pretrained ${1:+--tasks "$1"} ${2:+--param init="$2"}
