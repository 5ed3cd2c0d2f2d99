#!/usr/bin/env bash
# Rebuilds models/default from scratch with our own trainer: renders the INFOMR meshes
# (../shared/data, PCA-aligned, 5x6 grid, 32 px), meta-trains MetaView's deployable variant at the
# category level (5-way 1-shot, T = 3, paper loss weights, 10,000 tasks, canonical class split),
# exports it with verification, adds the int8 weights (calibrated on meta-validation views), and
# measures it through the runtime on 1,000 meta-test tasks.
# Resumable: the training run lives in runs/cat5w1s-metaview (the Table I run of
# experiments/category_5way1shot.sh, so both share one training).
#
#   bash models/reproduce-default.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
cargo build --release --bin metaview-export --bin metaview-runtime
RAYON_NUM_THREADS=1 train cat5w1s-metaview 10000 --set optim.policy=sample
target/release/metaview-export --checkpoint runs/cat5w1s-metaview --out models/default
# The int8 form of the native engine, calibrated on meta-validation views.
target/release/metaview-export --add-int8 models/default --dataset "$dataset" --split runs/cat5w1s-metaview/split.json
target/release/metaview-runtime eval --model models/default --dataset "$dataset" \
  --split runs/cat5w1s-metaview/split.json --tasks 1000 --seed 2024 --json \
  | tee experiments/results/default-model-runtime.json
