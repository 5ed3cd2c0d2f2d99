#!/usr/bin/env bash
# Table III (inter-category instance level): each task picks one class, its instances are the
# labels; meta-train / meta-val / meta-test classes are the canonical INFOMR split (disjoint).
# 5-way 1-shot, queries are the same instances from other start views. MetaView with the
# entropy weight lambda2 swept over 0.01 / 0.005 / 0.003 / 0.001, against RandomMultiView; same
# budget and test tasks. Resumable.
#
#   bash experiments/instance_inter.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-3000}
export RAYON_NUM_THREADS=1
inter=(--set data.task.mode='"inter-instance"')
train inter5w1s-ent0.01 "$tasks" "${inter[@]}" --set loss.entropy=0.01 \
  & train inter5w1s-ent0.005 "$tasks" "${inter[@]}" --set loss.entropy=0.005 \
  & wait
train inter5w1s-ent0.003 "$tasks" "${inter[@]}" --set loss.entropy=0.003 \
  & train inter5w1s-ent0.001 "$tasks" "${inter[@]}" --set loss.entropy=0.001 \
  & wait
train inter5w1s-random "$tasks" "${inter[@]}" --set optim.policy=random
for name in ent0.01 ent0.005 ent0.003 ent0.001 random; do
  evaluate inter5w1s-$name
done
