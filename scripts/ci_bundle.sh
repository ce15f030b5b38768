#!/usr/bin/env bash
# The drone path end to end in CI: `make bundle` (cross build, glibc floor, the qemu closed loop,
# cfmpc's source built offline from its tar) with RUN= on a small model trained here, so the
# bundle is also written and verified. Runs after `make test` and reuses its debug depthgen
# (DEPTHGEN=): the release build of the whole CLI would add a long build for nothing it checks.
set -euo pipefail
# The suite's build settings (make test), so its artifacts are reused.
export CARGO_INCREMENTAL=0
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
log() { echo "[ci-bundle] $*" >&2; }
DEPTHGEN="$ROOT/target/debug/depthgen"
[ -x "$DEPTHGEN" ] || cargo build --bin depthgen
WORK="$ROOT/target/ci-bundle"
rm -rf "$WORK"
mkdir -p "$WORK"
log "a small dataset and a scratch-encoder model (1 epoch)"
"$DEPTHGEN" gen --out "$WORK/data" --height 64 --width 96 --sequences 4 --frames 10 --quiet
"$DEPTHGEN" train --data "$WORK/data" --out "$WORK/run" --encoder scratch --scratch-features 4x6 \
  --history 2 --batch 4 --epochs 1 --quiet
RUN="$WORK/run" OUT="$WORK/bundle" DEPTHGEN="$DEPTHGEN" bash scripts/bundle.sh
test -f "$WORK/bundle/manifest.json"
log "bundle written and verified: $WORK/bundle"
