#!/usr/bin/env bash
# Where an x86 glimpse's time goes, by kernel: `perf record` (cpu-clock samples) of the shipped
# model's glimpses in a loop (runtime/core/examples/glimpse_loop.rs) on the detected kernels, f32
# then int8 dense layers; prints each kernel's share and its time per glimpse (share x the loop's
# mean). Pause other work on the machine first (the trainings: pkill -STOP -f metaview-train).
# Usage: bash bench/kernel_profile.sh [GLIMPSES]
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-100000}
command -v perf > /dev/null || { echo "error: perf is not installed (apt-get install linux-perf)" >&2; exit 2; }
cargo build --release -q -p metaview-core --example glimpse_loop
bin=target/release/examples/glimpse_loop
out=$(mktemp -d); trap 'rm -rf "$out"' EXIT
for mode in f32 int8; do
  flag=(); [ "$mode" = int8 ] && flag=(--int8)
  line=$(perf record -q -e cpu-clock -F 10000 -o "$out/$mode.data" "$bin" "$n" "${flag[@]}" 2> /dev/null)
  us=$(sed -E 's/.*: ([0-9.]+) us a glimpse/\1/' <<< "$line")
  echo "$line"
  perf report -i "$out/$mode.data" --no-children --sort symbol --stdio 2> /dev/null |
    awk -v us="$us" '/^ +[0-9.]+%/ { share = $1; sub(/%/, "", share); if (share + 0 >= 0.5) {
      name = $3; for (i = 4; i <= NF; i++) if ($i != "-") name = name " " $i;
      printf "  %6.2f %%  %7.2f us  %s\n", share, share * us / 100, name } }'
done
