# Sourced by tools/aarch64.sh and bench/aarch64-counts.sh: installs the AArch64 cross toolchain
# from Debian's packages where missing (idempotent, root or sudo) and exports what cargo needs to
# cross-build for aarch64-unknown-linux-gnu with Debian's rustc (rustc-web): RUSTC, the linker,
# static linking, CARGO_TARGET_DIR (default target/, its aarch64-cross/ folder, so the host
# build's artefacts, built by another rustc, are never invalidated). Sets `qemu_root` (qemu's -L
# root), `flags` (cargo's flags for the cross build) and `installed_at` (SECONDS after the
# installs).

sudo=()
if [ "$(id -u)" -ne 0 ]; then sudo=(sudo); fi

# --- Packages -------------------------------------------------------------------------------
packages=(rustc-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user)
installed() { [ "$(dpkg-query -W -f='${Status}' "$1" 2>/dev/null)" = "install ok installed" ]; }
missing=()
for p in "${packages[@]}"; do installed "$p" || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "aarch64: installing ${missing[*]}"
  if ! dpkg --print-foreign-architectures | grep -qx arm64; then
    "${sudo[@]}" dpkg --add-architecture arm64
  fi
  # A source this machine cannot reach only warns here; the install below says what is missing.
  "${sudo[@]}" apt-get update -qq || echo "aarch64: apt-get update reported errors (continuing)"
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "aarch64: packages present (${packages[*]})"
fi
installed_at=$SECONDS

# --- Toolchain ------------------------------------------------------------------------------
# rustc-web installs its binaries beside Debian's own rustc, under a versioned name: take the
# one the package ships.
rustc_web=$(dpkg -L rustc-web | grep -E '^/usr/bin/rustc(-web)?[-.0-9]*$' | head -n1 || true)
if [ -z "$rustc_web" ] || [ ! -x "$rustc_web" ]; then
  rustc_web=$(dpkg -L rustc-web | grep -E '/bin/rustc[^/]*$' | head -n1)
fi
sysroot=$("$rustc_web" --print sysroot)
if [ ! -d "$sysroot/lib/rustlib/aarch64-unknown-linux-gnu/lib" ]; then
  echo "aarch64: $rustc_web has no aarch64 standard library under $sysroot" >&2
  exit 1
fi
# The C library the cross linker links against (libc6-dev-arm64-cross), and qemu's -L root.
qemu_root=/usr/aarch64-linux-gnu
echo "aarch64: $("$rustc_web" --version) at $rustc_web (sysroot $sysroot); $(aarch64-linux-gnu-gcc --version | head -n1)"

export RUSTC="$rustc_web"
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
# Linked statically: the binaries need no glibc on the device. (Dynamically linked against the
# cross glibc, 2.36-8cross1 in bookworm, they need GLIBC_2.34 and, under qemu 7.2 here, hang in
# their first pthread_create, so in every test: libtest runs each test on a thread of its own.)
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C target-feature=+crt-static"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}/aarch64-cross"
# Debian's rustc may be older than the workspace's rust-version (1.89): bookworm's rustc-web was
# 1.85 before its 1.96 update. Cargo's check is skipped for this build only; the compiler still
# refuses anything it lacks. --locked: the workspace's Cargo.lock, as it is.
flags=(--ignore-rust-version --locked)

