#!/usr/bin/env bash
# The device core on a bare-metal Cortex-M7, outside CI (it needs -Zbuild-std, which stable cargo
# takes only with RUSTC_BOOTSTRAP=1): builds firmware-m7/ for thumbv7em-none-eabihf with Debian's
# rustc-web and its rust-web-src (core built from source), runs it on qemu-system-arm's MPS2-AN500
# board (Cortex-M7, semihosting), runs the host's `one_glimpse --int8-portable`, and compares
# their lines: the same glimpse of the shipped model's int8 weights, bit for bit (the outputs'
# CRC-32). Then prints the firmware's .text, .rodata and .bss. Installs its Debian packages where
# missing (with tools/aarch64-env.sh's, whose rustc-web it uses).
set -euo pipefail
cd "$(dirname "$0")/.."
source tools/aarch64-env.sh

sudo=()
if [ "$(id -u)" -ne 0 ]; then sudo=(sudo); fi
missing=()
for p in rust-web-src qemu-system-arm; do installed "$p" || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "cortex-m7: installing ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
if [ ! -f "$("$RUSTC" --print sysroot)/lib/rustlib/src/rust/library/core/Cargo.toml" ]; then
  echo "cortex-m7: $RUSTC has no library source (rust-web-src) for -Zbuild-std" >&2
  exit 1
fi
# Debian's rustc ships no rust-lld; the rustup toolchain's links the firmware (cortex-m-rt's
# link.x).
lld="$(rustc --print sysroot)/lib/rustlib/x86_64-unknown-linux-gnu/bin/rust-lld"
if [ ! -x "$lld" ]; then
  echo "cortex-m7: no rust-lld at $lld" >&2
  exit 1
fi

export RUSTC_BOOTSTRAP=1
export CARGO_TARGET_THUMBV7EM_NONE_EABIHF_LINKER="$lld"
unset CARGO_TARGET_DIR
(cd firmware-m7 && cargo build --release --locked)
elf=firmware-m7/target/thumbv7em-none-eabihf/release/metaview-firmware-m7
unset RUSTC RUSTC_BOOTSTRAP

board=$(timeout 120 qemu-system-arm -machine mps2-an500 -cpu cortex-m7 -nographic -monitor none \
  -semihosting-config enable=on,target=native -kernel "$elf")
host=$(cargo run -q -p metaview-core --example one_glimpse -- --int8-portable)
echo "cortex-m7 (qemu mps2-an500): $board"
echo "host ($(uname -m)):           $host"
if [ "$board" != "$host" ]; then
  echo "cortex-m7: the board's glimpse differs from the host's" >&2
  exit 1
fi
echo "cortex-m7: the same glimpse, bit for bit"
readelf -S -W "$elf" | python3 -c '
import sys
for line in sys.stdin:
    f = line.replace("[ ", "[").split()
    if len(f) > 5 and f[1] in (".vector_table", ".text", ".rodata", ".data", ".bss"):
        print(f"  {f[1]:<14} {int(f[5], 16):>8} bytes")
'
