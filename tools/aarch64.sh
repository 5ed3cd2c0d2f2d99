#!/usr/bin/env bash
# The device core (metaview-core) on AArch64: cross-built for aarch64-unknown-linux-gnu with
# Debian's rustc (rustc-web) and its arm64 standard library, its tests run in release under
# qemu-aarch64 twice: `-cpu cortex-a53` (NEON without dot products) and `-cpu max` (with them).
# The core's tests include the native engine against tract's outputs recorded on x86-64 (1,024
# real glimpses, every kernel set the CPU model has, no allocation). The device binary
# (`metaview-device`, no tract) is cross-built too and runs eight glimpses of the shipped model
# under each CPU model.
#
# Installs what it needs from Debian's packages, only where missing (idempotent, root or sudo).
# Prints one summary line per CPU model and exits non-zero if a run fails.
#
# Environment: CARGO_TARGET_DIR (default target/); the cross build goes to its aarch64-cross/
# folder, so the host build's artefacts, built by another rustc, are never invalidated.
set -euo pipefail
cd "$(dirname "$0")/.."
started=$SECONDS

# --- Packages and toolchain ------------------------------------------------------------------
source tools/aarch64-env.sh

# --- Build ----------------------------------------------------------------------------------
cargo build -p metaview-core --release --target aarch64-unknown-linux-gnu "${flags[@]}"
tests_json=$(cargo test -p metaview-core --release --target aarch64-unknown-linux-gnu "${flags[@]}" \
  --no-run --message-format=json)
mapfile -t binaries < <(printf '%s\n' "$tests_json" | python3 -c '
import json, sys
for line in sys.stdin:
    if not line.startswith("{"):
        continue
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("profile", {}).get("test") and m.get("executable"):
        print(m["executable"])
')
if [ ${#binaries[@]} -eq 0 ]; then
  echo "aarch64: no test binary built" >&2
  exit 1
fi
for b in "${binaries[@]}"; do
  if aarch64-linux-gnu-readelf -l "$b" | grep -q 'INTERP'; then
    need=$(aarch64-linux-gnu-objdump -T "$b" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -n1)
    echo "aarch64: $(basename "$b"): dynamically linked, needs glibc ${need#GLIBC_}"
  else
    echo "aarch64: $(basename "$b"): statically linked (glibc $(dpkg-query -W -f='${Version}' libc6-dev-arm64-cross) inside), needs no glibc"
  fi
done

# The device binary (native engines, no tract), built the same way, and its size.
cargo build -p metaview-runtime --release --target aarch64-unknown-linux-gnu "${flags[@]}" \
  --no-default-features --features device --bin metaview-device
device_bin="$CARGO_TARGET_DIR/aarch64-unknown-linux-gnu/release/metaview-device"
aarch64-linux-gnu-strip -o "$CARGO_TARGET_DIR/metaview-device.stripped" "$device_bin"
echo "aarch64: metaview-device $(stat -c %s "$CARGO_TARGET_DIR/metaview-device.stripped") bytes stripped"
built_at=$SECONDS

# --- Tests under qemu -----------------------------------------------------------------------
status=0
summary=()
for cpu in cortex-a53 max; do
  case $cpu in
    cortex-a53) what="NEON, no dot products" ;;
    max) what="NEON with dot products" ;;
  esac
  passed=0
  failed=0
  sets=""
  t0=$SECONDS
  for b in "${binaries[@]}"; do
    log="$CARGO_TARGET_DIR/qemu-$cpu-$(basename "$b").log"
    rc=0
    timeout 1200 qemu-aarch64 -L "$qemu_root" -cpu "$cpu" "$b" --test-threads 2 --nocapture >"$log" 2>&1 || rc=$?
    result=$(grep -E '^test result:' "$log" | tail -n1 || true)
    p=$(sed -nE 's/.* ([0-9]+) passed.*/\1/p' <<<"$result")
    f=$(sed -nE 's/.* ([0-9]+) failed.*/\1/p' <<<"$result")
    passed=$((passed + ${p:-0}))
    failed=$((failed + ${f:-0}))
    if [ $rc -ne 0 ] || [ -z "$result" ]; then
      status=1
      echo "aarch64: $(basename "$b") under -cpu $cpu failed (exit $rc); the end of $log:" >&2
      tail -n 40 "$log" >&2
    fi
    # What the kernel tests compared on this CPU model (the library's tests print it).
    found=$(grep -E '^kernel sets: portable vs' "$log" | sort -u | head -n1 || true)
    if [ -n "$found" ]; then sets=$found; fi
    # The native engine against tract's recorded outputs (tests/tract_fixture.rs prints a line per kernel set).
    grep -E '^tract fixture, ' "$log" | sed "s/^/aarch64 -cpu $cpu: /" || true
  done
  # The device binary on the shipped model: a few glimpses on the kernels this CPU model has.
  device=$(timeout 300 qemu-aarch64 -L "$qemu_root" -cpu "$cpu" "$device_bin" bench --model models/default \
    --glimpses-only 8 2>&1) || { status=1; echo "aarch64: metaview-device under -cpu $cpu failed: $device" >&2; }
  summary+=("aarch64 -cpu $cpu ($what): $passed passed, $failed failed in $((SECONDS - t0)) s; ${sets:-kernel sets: not reported}; metaview-device: $device")
done

echo
for line in "${summary[@]}"; do echo "$line"; done
echo "aarch64: $((SECONDS - started)) s in all (packages $((installed_at - started)) s, build $((built_at - installed_at)) s, qemu $((SECONDS - built_at)) s)"
exit $status
