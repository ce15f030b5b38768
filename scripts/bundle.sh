#!/usr/bin/env bash
# `make bundle`: cfmpc for the Jetson Xavier NX (JetPack 5.1: aarch64, glibc 2.31), checked
# here under qemu against the host controller; with RUN=<run folder> (and ENCODER=<weights>,
# HEADS=<n> for cached-encoder runs) also a bundle in ${OUT:-out/bundle} that carries it
# (DEPTHGEN=<binary> exports with an already built depthgen).
# Idempotent: installs only what is missing. Opt-in (not part of `make test`): it adds the arm64
# Debian architecture and about 500 MB of packages.
#
# The toolchain, as found to work on these machines: Debian's rustc-web/cargo-web 1.96 with
# libstd-rust-web-dev:arm64 (the rustup toolchain cannot use Debian's aarch64 std: E0514, so the
# build calls Debian's /usr/bin/rustc and /usr/bin/cargo), cargo-zigbuild + ziglang from PyPI
# for the `aarch64-unknown-linux-gnu.2.31` glibc floor, qemu-user to run the result (as
# `qemu-aarch64 BIN`; `-L /usr/aarch64-linux-gnu` mixes two glibc builds and threads hang).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
log() { echo "[bundle] $*" >&2; }

# --- toolchain ---------------------------------------------------------------------------------
if ! dpkg --print-foreign-architectures | grep -qx arm64; then
  log "adding the arm64 Debian architecture"
  dpkg --add-architecture arm64
  apt-get update -qq
fi
PACKAGES=(rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu binutils-aarch64-linux-gnu qemu-user)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  log "installing ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
fi
ZIGENV="$ROOT/.deps/zigbuild"
if [ ! -x "$ZIGENV/bin/cargo-zigbuild" ]; then
  log "installing cargo-zigbuild and ziglang into $ZIGENV"
  python3 -m venv "$ZIGENV"
  "$ZIGENV/bin/pip" install -q cargo-zigbuild ziglang
fi

# --- cross build -------------------------------------------------------------------------------
TARGET=aarch64-unknown-linux-gnu
CROSS_DIR="$ROOT/target/cross"
log "building cfmpc for $TARGET (glibc 2.31) with Debian's $(/usr/bin/rustc --version)"
PATH="$ZIGENV/bin:/usr/bin:/bin" RUSTC=/usr/bin/rustc CARGO=/usr/bin/cargo CARGO_TARGET_DIR="$CROSS_DIR" \
  "$ZIGENV/bin/cargo-zigbuild" zigbuild --release -p depthgen-deploy --bin cfmpc --target "$TARGET.2.31"
BIN="$CROSS_DIR/$TARGET/release/cfmpc"

# The glibc floor: no symbol newer than 2.31.
newest=$(aarch64-linux-gnu-objdump -T "$BIN" | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -V | tail -1)
if [ "$(printf '%s\n2.31\n' "$newest" | sort -V | tail -1)" != "2.31" ]; then
  log "cfmpc needs GLIBC_$newest, above JetPack 5's 2.31"; exit 1
fi
log "glibc floor ok: newest symbol GLIBC_$newest"
qemu-aarch64 "$BIN" --version

# --- the aarch64 build against the host controller (closed loop over UDP, under qemu) ----------
CFMPC_CROSS_BIN="$BIN" CFMPC_CROSS_LAUNCHER="$(command -v qemu-aarch64)" \
  cargo test -p depthgen-deploy --test deploy cross_built -- --ignored --nocapture

# --- cfmpc's source, vendored, built offline from the tar as the Jetson would ---------------------
bash scripts/cfmpc_source.sh "$ROOT/target/cfmpc-src.tar"

# --- the bundle --------------------------------------------------------------------------------
if [ -n "${RUN:-}" ]; then
  # DEPTHGEN=<binary>: an already built depthgen (CI reuses the test build's); else a release build.
  if [ -z "${DEPTHGEN:-}" ]; then
    cargo build --release -p depthgen -p depthgen-deploy --bins
    DEPTHGEN=./target/release/depthgen
  fi
  args=(export --run "$RUN" --out "${OUT:-out/bundle}" --cfmpc-aarch64 "$BIN" --cfmpc-source "$ROOT/target/cfmpc-src.tar")
  [ -n "${ENCODER:-}" ] && args+=(--encoder-weights "$ENCODER")
  [ -n "${HEADS:-}" ] && args+=(--heads "$HEADS")
  "$DEPTHGEN" "${args[@]}"
  "$DEPTHGEN" bundle verify "${OUT:-out/bundle}"
else
  log "cfmpc for the Jetson: $BIN (give RUN=<run folder> to also write a bundle)"
fi
