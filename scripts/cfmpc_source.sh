#!/usr/bin/env bash
# cfmpc's standalone source as the Jetson gets it: scripts/vendor_cfmpc.py writes the tree
# (cargo's normalised manifest of deploy/, its lock, every crate vendored), it is packed as a
# reproducible tar, and the tar is unpacked in a fresh folder and built there with
# `cargo build --offline --locked` and an empty CARGO_HOME (no registry cache to fall back on),
# as a drone without internet would. `make bundle` and the test suite both run this script.
#
# Usage: scripts/cfmpc_source.sh TAR        (TAR: where the source tar goes)
# CFMPC_SRC_PROFILE=release (default) or dev: the profile of the offline check build.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TAR="${1:?usage: cfmpc_source.sh TAR}"
PROFILE="${CFMPC_SRC_PROFILE:-release}"
case "$PROFILE" in
  release) DIR=release ;;
  dev) DIR=debug ;;
  *) echo "[cfmpc-source] CFMPC_SRC_PROFILE=$PROFILE: expected release or dev" >&2; exit 2 ;;
esac
log() { echo "[cfmpc-source] $*" >&2; }
CARGO="${CARGO:-cargo}"

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
python3 "$ROOT/scripts/vendor_cfmpc.py" "$WORK/tree/cfmpc-src"
mkdir -p "$(dirname "$TAR")"
tar --sort=name --mtime=@0 --owner=0 --group=0 --numeric-owner -C "$WORK/tree" -cf "$TAR.part" cfmpc-src
mv -f "$TAR.part" "$TAR"

mkdir -p "$WORK/check" "$WORK/cargo-home"
tar -C "$WORK/check" -xf "$TAR"
log "building the unpacked source offline ($PROFILE profile)"
(cd "$WORK/check/cfmpc-src" && CARGO_HOME="$WORK/cargo-home" CARGO_TARGET_DIR="$WORK/check/target" \
  "$CARGO" build --profile "$PROFILE" --offline --locked -q)
"$WORK/check/target/$DIR/cfmpc" --version
log "cfmpc-src.tar builds offline"
