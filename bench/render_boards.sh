#!/usr/bin/env bash
# Render time of the INFOMR meshes plain and with one and three boards beside every object, in
# turn, twice (the ratios are the figures to read; docs/BENCHMARKS.md). Needs ../shared/data.
#
#   bash bench/render_boards.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bin metaview-sim
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for round in 1 2; do
  for boards in 0 1 3; do
    if [ "$boards" = 0 ]; then extra=(); else extra=(--occluder-seed 1 --occluder-count "$boards"); fi
    start=$(date +%s.%N)
    target/release/metaview-sim render --meshes ../shared/data/infomr --align pca "${extra[@]}" \
      --out "$out/boards-$boards.safetensors" > /dev/null 2>&1
    end=$(date +%s.%N)
    echo "round $round, $boards boards: $(echo "$end - $start" | bc) s"
  done
done
