#!/usr/bin/env bash
# Table I (category level, 5-way 1-shot) on INFOMR with the canonical class split:
# MetaView and the baselines, each trained with the same budget, evaluated on the same
# meta-test tasks. Resumable: rerun after an interruption and every run continues where it stopped.
#
#   bash experiments/category_5way1shot.sh [TASKS]
#
# Writes runs/ (checkpoints, not committed) and experiments/results/*.json (committed).
set -euo pipefail
cd "$(dirname "$0")/.."
tasks=${1:-10000}
data=../shared/data
dataset=runs/infomr-pca.safetensors
mkdir -p runs experiments/results
cargo build --release --bin metaview-sim --bin metaview-train
[ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca --out "$dataset"

train() { # name, extra --set flags...
  local name=$1; shift
  local dir=runs/cat5w1s-$name
  if [ -f "$dir/state.json" ]; then
    target/release/metaview-train --resume "$dir" --quiet
  else
    target/release/metaview-train --quiet --out "$dir" \
      --set data.dataset="$dataset" --set data.split="$data/infomr-split.json" \
      --set optim.tasks="$tasks" "$@"
  fi
}
export RAYON_NUM_THREADS=1  # two single-threaded runs at a time use both cores best
train metaview --set optim.policy=sample & train random --set optim.policy=random & wait
train largest --set optim.policy=largest & train oneview --set optim.policy=random --set model.glimpses=1 & wait

for name in metaview random largest oneview; do
  target/release/metaview-train eval --checkpoint runs/cat5w1s-$name --tasks 1000 --seed 2024 --json \
    > experiments/results/cat5w1s-$name.json
  cat experiments/results/cat5w1s-$name.json
done
