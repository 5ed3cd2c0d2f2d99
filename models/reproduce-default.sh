#!/usr/bin/env bash
# Rebuilds models/default from scratch with our own trainer: renders the INFOMR meshes
# (../shared/data, PCA-aligned, 5x6 grid, 32 px) with 3 augmented copies of every meta-training
# mesh, meta-trains MetaView's deployable variant at the category level (5-way 1-shot, T = 3,
# paper loss weights, 10,000 tasks, canonical class split), exports it with verification, adds
# the int8 weights (calibrated on meta-validation views), and measures it through the runtime on
# 1,000 meta-test tasks. Resumable: the training run lives in runs/cat5w1s-metaview-aug3 (the
# MetaView run of experiments/augmentation.sh, so both share one training).
#
#   bash models/reproduce-default.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source experiments/common.sh
cargo build --release --bin metaview-export --bin metaview-runtime
augmented=runs/infomr-pca-aug3.safetensors
[ -f "$augmented" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca \
  --augment 3 --augment-split "$data/infomr-split.json" --out "$augmented"
dataset=$augmented RAYON_NUM_THREADS=1 train cat5w1s-metaview-aug3 10000 --set optim.policy=sample
target/release/metaview-export --checkpoint runs/cat5w1s-metaview-aug3 --out models/default
# The int8 form of the native engine, calibrated on meta-validation views (plain renders).
target/release/metaview-export --add-int8 models/default --dataset runs/infomr-pca.safetensors \
  --split runs/cat5w1s-metaview-aug3/split.json
target/release/metaview-runtime eval --model models/default --dataset runs/infomr-pca.safetensors \
  --split runs/cat5w1s-metaview-aug3/split.json --tasks 1000 --seed 2024 --json \
  | tee experiments/results/default-model-runtime.json
