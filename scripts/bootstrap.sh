#!/usr/bin/env bash
# Idempotent set-up for a fresh machine: Debian packages for offscreen EGL rendering and the
# MuJoCo 3.17.0 shared library from its PyPI wheel, unpacked into .deps/mujoco/lib, and the
# Python peers of the PX4 tests (Cyclone DDS, rosbags) in .deps/py.
# Safe to run any number of times; it only downloads or installs what is missing.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MUJOCO_VERSION="3.17.0"
LIB_DIR="$ROOT/.deps/mujoco/lib"

log() { echo "[bootstrap] $*" >&2; }

# --- Debian packages --------------------------------------------------------------------------
# Mesa's software EGL (llvmpipe) for machines without a GPU; on a GPU machine NVIDIA's EGL vendor
# library is picked by libglvnd instead. Build tools for the crates that compile C (zstd, lz4);
# the reference minisign (C) checks that signed bundles verify outside depthgen too.
# python3-venv holds the independent peers of the PX4 tests (below). Slurm (slurmctld, slurmd,
# munge, the client) runs the one-node cluster `depthgen slurm` is tested on (started by hand by
# scripts/slurm_cluster.sh, never as a service).
PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libhdf5-dev pkg-config gcc g++ make python3 python3-pip python3-venv minisign slurmctld slurmd munge slurm-client)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  # python3 may come from pyenv rather than Debian; only install it from apt when absent.
  filtered=()
  for p in "${missing[@]}"; do
    case "$p" in
      python3) command -v python3 >/dev/null || filtered+=("$p") ;;
      python3-pip) python3 -m pip --version >/dev/null 2>&1 || filtered+=("$p") ;;
      python3-venv) python3 -c "import ensurepip, venv" >/dev/null 2>&1 || filtered+=("$p") ;;
      gcc|g++|make) command -v "$p" >/dev/null || filtered+=("$p") ;;
      *) filtered+=("$p") ;;
    esac
  done
  if [ "${#filtered[@]}" -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    log "installing Debian packages: ${filtered[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${filtered[@]}"
  fi
fi

# --- MuJoCo shared library from the PyPI wheel --------------------------------------------------
if [ ! -f "$LIB_DIR/libmujoco.so.$MUJOCO_VERSION" ] || [ ! -L "$LIB_DIR/libmujoco.so" ]; then
  TMP="$(mktemp -d)"
  trap 'rm -rf "$TMP"' EXIT
  log "downloading mujoco==$MUJOCO_VERSION wheel from PyPI"
  python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$TMP" "mujoco==$MUJOCO_VERSION"
  mkdir -p "$LIB_DIR"
  python3 - "$TMP" "$LIB_DIR" "$MUJOCO_VERSION" <<'PY'
import glob, os, sys, zipfile
tmp, lib_dir, version = sys.argv[1:4]
wheel = glob.glob(os.path.join(tmp, "mujoco-*.whl"))[0]
name = f"mujoco/libmujoco.so.{version}"
with zipfile.ZipFile(wheel) as z:
    data = z.read(name)
part = os.path.join(lib_dir, f"libmujoco.so.{version}.part")
with open(part, "wb") as f:
    f.write(data)
os.chmod(part, 0o755)
os.replace(part, os.path.join(lib_dir, f"libmujoco.so.{version}"))
PY
  ln -sfn "libmujoco.so.$MUJOCO_VERSION" "$LIB_DIR/libmujoco.so"
  log "MuJoCo $MUJOCO_VERSION in $LIB_DIR"
fi

# --- Independent peers of the PX4 tests, in .deps/py ----------------------------------------------
# Cyclone DDS (its C library comes in the wheel) plays PX4 against cfmpc over loopback; rosbags
# serializes px4_msgs from .msg text for the golden CDR; onnxruntime runs a bundle's perception.py
# in the tests; Pillow encodes the JPEG and 16-bit PNG of the bags the import tests write. Pinned;
# reinstalled when the pins change.
PY_DIR="$ROOT/.deps/py"
PY_PEERS="cyclonedds==11.0.1 rosbags==0.11.9 onnxruntime==1.32.0 pillow==11.3.0"
if [ "$(cat "$PY_DIR/.peers" 2>/dev/null)" != "$PY_PEERS" ]; then
  log "installing $PY_PEERS into $PY_DIR"
  rm -rf "$PY_DIR"
  python3 -m venv "$PY_DIR"
  # shellcheck disable=SC2086
  "$PY_DIR/bin/pip" install --quiet $PY_PEERS
  echo "$PY_PEERS" > "$PY_DIR/.peers"
fi

# --- Rust toolchain pieces -------------------------------------------------------------------------
command -v cargo >/dev/null || { log "cargo not found: install Rust (https://rustup.rs)"; exit 1; }
log "ready (MUJOCO_DYNAMIC_LINK_DIR=$LIB_DIR is set by .cargo/config.toml)"
