#!/usr/bin/env bash
# Meta-training throughput, MetaView (candle) and the same model and task in PyTorch, side by side
# on this machine: 5-way 1-shot, 5 queries per class, T = 3, on 2 threads and on 1. MetaView runs
# the paper's meta-batch of 2 tasks one per thread; PyTorch splits each task's ops across its
# threads (its way of using 2 cores). Installs torch, numpy and
# safetensors from the package registry into a virtual environment under runs/ (not in CI).
#
#   bash bench/throughput.sh
set -euo pipefail
cd "$(dirname "$0")/.."
data=../shared/data
dataset=runs/infomr-pca.safetensors
mkdir -p runs
cargo build --release --bin metaview-sim --bin metaview-train
[ -f "$dataset" ] || target/release/metaview-sim render --meshes "$data/infomr" --align pca --out "$dataset"
if [ ! -x runs/torch-venv/bin/python ]; then
  python3 -m venv runs/torch-venv
  runs/torch-venv/bin/pip install --quiet torch numpy safetensors
fi
for round in 1 2; do
  echo "round $round"
  target/release/metaview-train bench --set data.dataset="$dataset" --set data.split="$data/infomr-split.json" --tasks 20
  RAYON_NUM_THREADS=1 target/release/metaview-train bench --set data.dataset="$dataset" --set data.split="$data/infomr-split.json" --tasks 20 | sed 's/^/1 thread: /'
  runs/torch-venv/bin/python bench/pytorch_reference.py "$dataset" "$data/infomr-split.json" --tasks 20 --threads 2
  runs/torch-venv/bin/python bench/pytorch_reference.py "$dataset" "$data/infomr-split.json" --tasks 20 --threads 2 --channels-last
  runs/torch-venv/bin/python bench/pytorch_reference.py "$dataset" "$data/infomr-split.json" --tasks 20 --threads 1
done
