#!/usr/bin/env bash
# A world where views differ in what they reveal: Table I's setup (category level, 5-way 1-shot,
# INFOMR, canonical split, T = 3) with a board beside every object (`metaview-sim render
# --occluder-seed 1`: a 3.6 x 3.6 board 1.1 object radii from the centre, facing the object from a
# direction uniform on the sphere, hiding it from about a fifth of the views). MetaView against
# the fixed walks on the same network and tasks, and against LargestMultiView and RandomMultiView
# trained on the same data. Resumable.
#
#   bash experiments/board.sh [TASKS]
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
dataset=runs/infomr-pca-board.safetensors
[ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca \
  --occluder-seed 1 --out "$dataset"
tasks=${1:-6000}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train board-metaview "$tasks" --set optim.policy=sample & train board-largest "$tasks" --set optim.policy=largest & wait
export RAYON_NUM_THREADS=2
evaluate_as board-metaview-vs-largest board-metaview --versus largest
evaluate_as board-metaview-walk-ceiling board-metaview --policy largest --walk-ceiling
evaluate board-largest
