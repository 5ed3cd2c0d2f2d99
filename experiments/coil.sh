#!/usr/bin/env bash
# Instance level on real photographs: COIL-20's 20 objects (72 turntable photos each) on a
# 1 x 12 grid (every 30 degrees), one class whose instances are the labels: 5 meta-test,
# 5 meta-validation and 10 meta-train objects. 5-way 1-shot, T = 3, queries are the same objects
# from other start views; MetaView and the three view-selection baselines, same budget and test
# tasks. Resumable.
#
#   bash experiments/coil.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
tasks=${1:-1500}
export RAYON_NUM_THREADS=1
coil=runs/coil20-1x12.safetensors
[ -f "$coil" ] || target/release/metaview-sim import-images --layout coil --dir "$data/coil-20" --grid 1x12 \
  --size 32 --one-class coil --out "$coil"
# The canonical INFOMR split does not apply: the instance fractions cut the one class.
setup=(--set data.dataset="$coil" --set data.split='""' --set data.task.mode='"intra-instance"'
  --set data.intra_class=coil --set 'data.instance_fractions=[0.25, 0.34]' --set optim.validate_every=500)
train coil5w1s-metaview "$tasks" "${setup[@]}" --set optim.policy=sample \
  & train coil5w1s-random "$tasks" "${setup[@]}" --set optim.policy=random \
  & wait
train coil5w1s-largest "$tasks" "${setup[@]}" --set optim.policy=largest \
  & train coil5w1s-oneview "$tasks" "${setup[@]}" --set optim.policy=random --set model.glimpses=1 \
  & wait
for name in metaview random largest oneview; do
  evaluate coil5w1s-$name
done
