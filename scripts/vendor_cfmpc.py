#!/usr/bin/env python3
"""Writes cfmpc's standalone source tree for the bundle: deploy/src, a Cargo.toml without the
workspace's inheritance, the workspace's Cargo.lock pruned by cargo to cfmpc's graph, and every
crate vendored (`cargo vendor`) so `cargo build --release --offline` works on the Jetson.

Cargo.lock is feature- and platform-agnostic, so it names crates cfmpc never builds on Linux
(windows-sys, nalgebra's optional glam versions: ~80 MB). Those are replaced by stubs (their
Cargo.toml and an empty lib.rs, checksums of their files dropped); the crates built for
aarch64-unknown-linux-gnu, listed by `cargo tree`, are kept whole.

Usage: scripts/vendor_cfmpc.py OUT_DIR
"""
import json
import os
import re
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CARGO_TOML = """[package]
name = "depthgen-deploy"
version = "{version}"
edition = "2024"
rust-version = "1.95"
license = "Apache-2.0"
description = "cfmpc: the collision-aware NMPC of depthgen (standalone source for the drone)"

[dependencies]
nalgebra = {{ version = "0.34", default-features = false, features = ["std", "serde-serialize"] }}
serde = {{ version = "1", features = ["derive"] }}
serde_json = {{ version = "1", features = ["float_roundtrip"] }}
thiserror = "2"
clap = {{ version = "4.5", features = ["derive"] }}
rustdds = {{ version = "0.15", default-features = false }}
byteorder = "1.5"

[[bin]]
name = "cfmpc"
path = "src/bin/cfmpc.rs"

[profile.release]
debug = "line-tables-only"

# Standalone: never part of an enclosing workspace.
[workspace]
"""


def run(args, cwd):
    return subprocess.run(args, cwd=cwd, check=True, stdout=subprocess.PIPE, text=True).stdout


def main():
    out = os.path.abspath(sys.argv[1])
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    shutil.copytree(os.path.join(ROOT, "deploy", "src"), os.path.join(out, "src"))
    shutil.copy(os.path.join(ROOT, "deploy", "PROTOCOL.md"), out)
    version = re.search(r'^version = "([^"]+)"', open(os.path.join(ROOT, "Cargo.toml")).read(), re.M).group(1)
    with open(os.path.join(out, "Cargo.toml"), "w") as f:
        f.write(CARGO_TOML.format(version=version))
    shutil.copy(os.path.join(ROOT, "Cargo.lock"), out)
    # Prunes the lock to cfmpc's graph (same versions as the workspace), then vendors it.
    run(["cargo", "tree", "--offline", "-q"], out)
    config = subprocess.run(["cargo", "vendor", "--versioned-dirs", "-q", "vendor"], cwd=out, check=True,
                            stdout=subprocess.PIPE, text=True).stdout
    os.makedirs(os.path.join(out, ".cargo"), exist_ok=True)
    with open(os.path.join(out, ".cargo", "config.toml"), "w") as f:
        f.write(config)
    tree = run(["cargo", "tree", "--offline", "--target", "aarch64-unknown-linux-gnu",
                "-e", "normal,build", "--prefix", "none", "--no-dedupe"], out)
    needed = set()
    for line in tree.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].startswith("v"):
            needed.add("%s-%s" % (parts[0], parts[1][1:]))
    stubbed = 0
    vendor = os.path.join(out, "vendor")
    for name in sorted(os.listdir(vendor)):
        if name in needed:
            continue
        d = os.path.join(vendor, name)
        with open(os.path.join(d, ".cargo-checksum.json")) as f:
            checksum = json.load(f)
        manifest = open(os.path.join(d, "Cargo.toml")).read()
        shutil.rmtree(d)
        os.makedirs(os.path.join(d, "src"))
        with open(os.path.join(d, "Cargo.toml"), "w") as f:
            f.write(manifest)
        open(os.path.join(d, "src", "lib.rs"), "w").close()
        with open(os.path.join(d, ".cargo-checksum.json"), "w") as f:
            json.dump({"files": {}, "package": checksum.get("package")}, f)
        stubbed += 1
    with open(os.path.join(out, "BUILD.md"), "w") as f:
        f.write("# cfmpc from source\n\n`cargo build --release --offline` (Rust >= 1.95) builds "
                "`target/release/cfmpc`; every crate is vendored in `vendor/` (crates not built on "
                "Linux are stubs). Protocol: PROTOCOL.md.\n")
    sys.stderr.write("cfmpc source: %d crates vendored, %d stubbed (not built on Linux)\n" % (len(needed), stubbed))


if __name__ == "__main__":
    main()
