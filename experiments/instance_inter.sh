#!/usr/bin/env bash
# Table III (inter-category instance level): each task picks one class, its instances are the
# labels; meta-train / meta-val / meta-test classes are the canonical INFOMR split (disjoint).
# 5-way 1-shot, queries are the same instances from other start views. MetaView with the
# entropy weight lambda2 swept over 0.01 / 0.005 / 0.003 / 0.001, against RandomMultiView and
# LargestMultiView; same
# budget and test tasks. Resumable.
#
#   bash experiments/instance_inter.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-2000}
export RAYON_NUM_THREADS=1
inter=(--set data.task.mode='"inter-instance"')
for run in ent0.01:0.01 ent0.005:0.005 ent0.003:0.003 ent0.001:0.001; do
  train "inter5w1s-${run%%:*}" "$tasks" "${inter[@]}" --set loss.entropy="${run##*:}" &
done
train inter5w1s-random "$tasks" "${inter[@]}" --set optim.policy=random &
train inter5w1s-largest "$tasks" "${inter[@]}" --set optim.policy=largest &
wait
for name in ent0.01 ent0.005 ent0.003 ent0.001 random largest; do
  evaluate inter5w1s-$name
done
