#!/usr/bin/env bash
# The device path side by side on this machine, in one run (docs/BENCHMARKS.md, "Device path"):
# metaview-runtime bench --json (native and tract glimpses, frames, enrolment, recognition, one
# and two cores), ONNX Runtime on the same perception.onnx with one thread, this core's f32 FMA
# peak with the native engine's instruction set (the arithmetic floor), and valgrind's
# instruction counts per glimpse (stable where wall time is noisy). Five rounds; the table takes
# the median of the rounds' medians and shows their spread. Installs onnxruntime and numpy from
# the package registry into a virtual environment under runs/ (never in CI).
#
#   bash bench/device.sh            # writes the table into docs/BENCHMARKS.md
set -euo pipefail
cd "$(dirname "$0")/.."
model=${MODEL:-models/default}
out=runs/device-bench
mkdir -p "$out"
cargo build --release --bin metaview-runtime
cc -O2 -mavx2 -mfma bench/fma_peak.c -o "$out/fma_peak"
if [ ! -x runs/ort-venv/bin/python ] || ! runs/ort-venv/bin/python -c 'import onnxruntime' 2>/dev/null; then
  python3 -m venv runs/ort-venv
  runs/ort-venv/bin/pip install --quiet onnxruntime numpy
fi
for round in 1 2 3 4 5; do
  "$out/fma_peak" > "$out/peak-$round.txt"
  target/release/metaview-runtime bench --json --tract --repeat 400 --model "$model" > "$out/bench-$round.json"
  runs/ort-venv/bin/python bench/ort_glimpse.py "$model/perception.onnx" > "$out/ort-$round.json"
  echo "round $round: peak $(cat "$out/peak-$round.txt") GFLOP/s" >&2
done
# Instructions per glimpse: the difference of 110 and 10 glimpses, over 100.
for engine in native native-int8 tract; do
  for n in 10 110; do
    valgrind --tool=callgrind --callgrind-out-file="$out/callgrind-$engine-$n.out" \
      target/release/metaview-runtime bench --model "$model" --engine "$engine" --glimpses-only "$n" \
      > /dev/null 2> "$out/callgrind-$engine-$n.log"
  done
done
python3 bench/device_table.py "$out" docs/BENCHMARKS.md "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
