#!/usr/bin/env bash
# Table II (intra-category instance level): the instances of one large INFOMR class (Jet, 143
# meshes) are the labels; the run folder's instances.json cuts them into disjoint meta-train /
# meta-val / meta-test instances. 5-way 1-shot, queries are the same instances from other start
# views. MetaView against RandomMultiView, LargestMultiView and RandomOneView, same budget and
# test tasks. Resumable.
#
#   bash experiments/instance_intra.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-5000}
export RAYON_NUM_THREADS=1
intra=(--set data.task.mode='"intra-instance"' --set data.intra_class=Jet)
train intra5w1s-jet-metaview "$tasks" "${intra[@]}" --set optim.policy=sample \
  & train intra5w1s-jet-random "$tasks" "${intra[@]}" --set optim.policy=random \
  & wait
train intra5w1s-jet-largest "$tasks" "${intra[@]}" --set optim.policy=largest \
  & train intra5w1s-jet-oneview "$tasks" "${intra[@]}" --set optim.policy=random --set model.glimpses=1 \
  & wait
for name in metaview random largest oneview; do
  evaluate intra5w1s-jet-$name
done
evaluate_as intra5w1s-jet-metaview-largest-moves intra5w1s-jet-metaview --policy largest
