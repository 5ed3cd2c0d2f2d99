#!/usr/bin/env bash
# MetaView started from the many-shot recognizer's weights (pre-training on all meta-training
# classes, then the paper's meta-training: the deployable variant, REINFORCE + entropy), Table I's
# setup. INIT is a many-shot run folder (default: runs/cat5w1s-manyshot-at9000, a copy of
# runs/cat5w1s-manyshot's best checkpoint at 9,000 tasks). Resumable.
#
#   bash experiments/pretrained.sh [TASKS] [INIT]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-3000}
init=${2:-runs/cat5w1s-manyshot-at9000}
export RAYON_NUM_THREADS=1
train cat5w1s-metaview-pretrained "$tasks" --set optim.policy=sample --set optim.init_from="$init"
evaluate cat5w1s-metaview-pretrained
evaluate_as cat5w1s-metaview-pretrained-largest-moves cat5w1s-metaview-pretrained --policy largest
