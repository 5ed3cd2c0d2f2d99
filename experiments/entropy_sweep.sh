#!/usr/bin/env bash
# Does a larger entropy weight lambda2 keep the learned policy from collapsing onto one move?
# MetaView, category 5-way 1-shot on INFOMR (canonical split), lambda2 in {0.05, 0.3}; compare
# with lambda2 = 0.003 in experiments/category_5way1shot.sh. Resumable.
#
#   bash experiments/entropy_sweep.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1
train cat5w1s-metaview-ent0.05 "$tasks" --set loss.entropy=0.05 &
train cat5w1s-metaview-ent0.3 "$tasks" --set loss.entropy=0.3 &
wait
evaluate cat5w1s-metaview-ent0.05
evaluate cat5w1s-metaview-ent0.3
