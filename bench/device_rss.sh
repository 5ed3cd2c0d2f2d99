#!/usr/bin/env bash
# Peak RSS of a whole `metaview-device recognize` on x86 (the ARM issue's target: at most 4 MiB
# plus the weights file the engine loads): the shipped model, a two-object gallery enrolled from
# the procedural set, three 640 x 480 PGM frames on stdin. Prints one line per engine:
#   ENGINE peak_rss_kb=N weights_bytes=N target_kib=N binary_bytes=N
# The binary is the device build: the `device` profile (whole-program LTO, one codegen unit) and
# glibc linked statically, so that neither the loader nor a shared libc is mapped.
# Usage: bash bench/device_rss.sh [MODEL]   (default models/default; BIN=PATH measures another build)
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-models/default}
if [ -z "${BIN:-}" ]; then
  RUSTFLAGS="-C target-feature=+crt-static" cargo build -q --profile device --target x86_64-unknown-linux-gnu \
    -p metaview-runtime --no-default-features --features device --bin metaview-device
fi
cargo build --release -q --bin metaview-sim
bin=${BIN:-target/x86_64-unknown-linux-gnu/device/metaview-device}
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
target/release/metaview-sim render --procedural --instances 1 --out "$work/objects.safetensors" >/dev/null 2>&1
"$bin" enroll --model "$model" --gallery "$work/gallery.bin" \
  --object "a=dataset:$work/objects.safetensors#0" --object "b=dataset:$work/objects.safetensors#1" >/dev/null 2>&1
# Three frames: a bright disc on a dark background, 640 x 480, binary PGM (P5).
python3 - "$work/frames.pgm" <<'PY'
import sys
w, h = 640, 480
rows = bytearray()
for y in range(h):
    for x in range(w):
        rows.append(200 if (x - 320) ** 2 + (y - 240) ** 2 < 150 ** 2 else 30)
frame = b"P5\n640 480\n255\n" + bytes(rows)
open(sys.argv[1], "wb").write(frame * 3)
PY
strip -o "$work/stripped" "$bin"
for engine in native native-int8; do
  weights="$model/perception.weights"; [ "$engine" = native-int8 ] && weights="$model/perception.int8.weights"
  [ -f "$weights" ] || continue
  rss=$( { /usr/bin/time -f '%M' "$bin" recognize --model "$model" --engine "$engine" --gallery "$work/gallery.bin" \
    --source - < "$work/frames.pgm" >/dev/null; } 2>&1 | tail -1)
  bytes=$(stat -c %s "$weights")
  echo "$engine peak_rss_kb=$rss weights_bytes=$bytes target_kib=$(( 4096 + bytes / 1024 )) binary_bytes=$(stat -c %s "$work/stripped")"
done
