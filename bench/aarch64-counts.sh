#!/usr/bin/env bash
# Instructions per glimpse of the native engine on AArch64, counted under qemu-aarch64: the
# cross-built device binary (metaview-device, static, with its symbols) runs N glimpses of a
# model (`bench --glimpses-only N`), qemu translates one guest instruction per block
# (-singlestep) and logs every block it executes (-d exec,nochain) whose address lies in the
# glimpse's code (-dfilter: the core's native engine and kernels, libm, and the C library's
# memcpy/memset family). Each log line is then one executed instruction, with its symbol. The
# counts of 0 glimpses (loading, whose parsing also runs core code) are subtracted from those of
# GLIMPSES and divided by GLIMPSES, per symbol and per instruction class; the classes give a
# throughput bound for a Cortex-A72 (a prediction, labelled so: bench/aarch64_classes.py).
#
# Usage: bench/aarch64-counts.sh [MODEL] [GLIMPSES] [LINE]   (default models/default, 2, every
# line; LINE is a substring of the labels below, e.g. "dot-product", to count only those). The int8 lines
# run the model's int8 file, whichever element type it is (1: dense layers; 2: convolutions too).
# For every kernel set and precision a CPU model has (portable and NEON on -cpu cortex-a53, the
# dot-product set on -cpu max), prints a line of totals and the symbols above 1 % of them.
# Deterministic: the same build gives the same counts. Not a time: see docs/BENCHMARKS.md for how
# the counts become a (labelled) prediction.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-models/default}
glimpses=${2:-2}
only=${3:-}

source tools/aarch64-env.sh
cargo build -p metaview-runtime --release --target aarch64-unknown-linux-gnu "${flags[@]}" \
  --no-default-features --features device --bin metaview-device
bin="$CARGO_TARGET_DIR/aarch64-unknown-linux-gnu/release/metaview-device"

# The glimpse's code, as qemu -dfilter ranges (start+size, hexadecimal).
ranges=$(aarch64-linux-gnu-nm -C --defined-only -S "$bin" | python3 -c '
import re, sys
keep = re.compile(r"metaview_core::native|libm::|^(__)?mem(cpy|set|move)|^__memcpy|^__memset|^__memmove")
out = []
for line in sys.stdin:
    parts = line.split(maxsplit=3)
    if len(parts) == 4 and parts[2] in "tTwW" and keep.search(parts[3]):
        out.append(f"0x{parts[0]}+0x{parts[1]}")
print(",".join(out))
')
if [ -z "$ranges" ]; then
  echo "aarch64-counts: no native-engine symbols found in $bin" >&2
  exit 1
fi

# Executed instructions of `qemu ... bench --glimpses-only N EXTRA...` as JSON: per symbol, and
# per instruction class (bench/aarch64_classes.py) from the disassembly qemu logs (-d in_asm).
count() {
  local cpu=$1 n=$2
  shift 2
  qemu-aarch64 -L "$qemu_root" -cpu "$cpu" -singlestep -d in_asm,exec,nochain -dfilter "$ranges" -D /dev/stderr \
    "$bin" bench --model "$model" --glimpses-only "$n" "$@" 2>&1 >/dev/null | python3 bench/aarch64_classes.py count
}

report() {
  local label=$1 cpu=$2
  shift 2
  if [ -n "$only" ] && [[ "$label" != *"$only"* ]]; then return; fi
  local base full
  base=$(count "$cpu" 0 "$@")
  full=$(count "$cpu" "$glimpses" "$@")
  python3 bench/aarch64_classes.py report "$label" "$cpu" "$glimpses" "$base" "$full"
}

report "f32, portable kernels" cortex-a53 --portable-kernels
report "f32, NEON" cortex-a53
report "int8, portable kernels" cortex-a53 --engine native-int8 --portable-kernels
report "int8, NEON" cortex-a53 --engine native-int8
report "f32, NEON (dot-product set)" max
report "int8, NEON dot-product set" max --engine native-int8
