#!/usr/bin/env bash
# The deployable variant (heads only) against the paper's variant (MAML on every weight, one
# first-order step on the support's per-object loss, a meta-learned fixed 5-way head), Table I's
# setup (category level, 5-way 1-shot, canonical INFOMR split). The paper's inner rate 1e-3 and
# a larger one. Resumable.
#
#   bash experiments/paper_variant.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-2000}
export RAYON_NUM_THREADS=1
paper=(--set adaptation.variant='"all-parameters"')
train cat5w1s-paper-lr0.001 "$tasks" "${paper[@]}" --set adaptation.inner_rate=0.001 \
  & train cat5w1s-paper-lr0.1 "$tasks" "${paper[@]}" --set adaptation.inner_rate=0.1 \
  & wait
evaluate cat5w1s-paper-lr0.001
evaluate cat5w1s-paper-lr0.1
