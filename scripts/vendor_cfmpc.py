#!/usr/bin/env python3
"""Writes cfmpc's standalone source tree for the bundle, derived from the crate's own manifest:
`cargo package -p depthgen-deploy` gives cargo's normalised package (workspace inheritance
resolved, every dependency section kept: target-specific ones, features, dev-dependencies) and
its Cargo.lock (the workspace's versions, pruned to the package's graph). Nothing here lists a
dependency: a crate added to deploy/Cargo.toml reaches the drone's source by itself.

Then every crate of the lock is vendored (`cargo vendor --locked`) so `cargo build --release
--offline --locked` works on the Jetson. Cargo.lock is feature- and platform-agnostic, so it
names crates cfmpc never builds on Linux (windows-sys, nalgebra's optional glam versions, the
dev-dependencies: ~100 MB). Those are replaced by stubs (their Cargo.toml and an empty lib.rs,
checksums of their files dropped); the crates built for aarch64 and x86_64 Linux, listed by
`cargo tree`, are kept whole.

Usage: scripts/vendor_cfmpc.py OUT_DIR
"""
import glob
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "depthgen-deploy"
# The targets whose crates are kept whole: the Jetson, and the host that checks the tree builds.
TARGETS = ["aarch64-unknown-linux-gnu", "x86_64-unknown-linux-gnu"]


def cargo():
    return os.environ.get("CARGO", "cargo")


def run(args, cwd):
    return subprocess.run(args, cwd=cwd, check=True, stdout=subprocess.PIPE, text=True).stdout


def packaged_crate(work):
    """`cargo package` of the deploy crate into `work`: the path of its .crate file."""
    subprocess.run([cargo(), "package", "-p", PACKAGE, "--no-verify", "--allow-dirty", "-q",
                    "--target-dir", work], cwd=ROOT, check=True)
    crates = glob.glob(os.path.join(work, "package", "%s-*.crate" % PACKAGE))
    if len(crates) != 1:
        sys.exit("vendor_cfmpc: expected one %s .crate in %s, found %d" % (PACKAGE, work, len(crates)))
    return crates[0]


def unpack(crate, out):
    """The .crate's one top-level folder, unpacked as `out` (tarfile's data filter: no links
    out of the tree, no absolute names)."""
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(crate, "r:gz") as tar:
            tar.extractall(tmp, filter="data")
        tops = os.listdir(tmp)
        if len(tops) != 1:
            sys.exit("vendor_cfmpc: %s holds %d top-level entries, expected one" % (crate, len(tops)))
        shutil.move(os.path.join(tmp, tops[0]), out)


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    sys.exit("vendor_cfmpc: workspace profile value %r is not a scalar" % (v,))


def standalone_tail():
    """What a package outside its workspace loses, from the workspace's own manifest: the
    release profile (scalar keys), and an empty [workspace] so an enclosing folder's Cargo.toml
    is never taken for its workspace."""
    with open(os.path.join(ROOT, "Cargo.toml"), "rb") as f:
        release = tomllib.load(f).get("profile", {}).get("release", {})
    lines = ["", "# From the workspace's Cargo.toml (vendor_cfmpc.py)."]
    if release:
        lines.append("[profile.release]")
        lines += ["%s = %s" % (k, toml_value(v)) for k, v in sorted(release.items())]
    lines += ["", "# Standalone: never part of an enclosing workspace.", "[workspace]", ""]
    return "\n".join(lines)


def vendor(out):
    """Every crate of the lock into out/vendor, and the source replacement cargo prints."""
    # Not -q: cargo prints the source replacement on stdout only when not quiet.
    config = subprocess.run([cargo(), "vendor", "--locked", "--versioned-dirs", "vendor"], cwd=out,
                            check=True, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True).stdout
    if "vendored-sources" not in config:
        sys.exit("vendor_cfmpc: cargo vendor printed no source replacement")
    os.makedirs(os.path.join(out, ".cargo"), exist_ok=True)
    with open(os.path.join(out, ".cargo", "config.toml"), "w") as f:
        f.write(config)


def needed_crates(out):
    """`name-version` of every crate built (normal and build edges) for one of TARGETS."""
    needed = set()
    for target in TARGETS:
        tree = run([cargo(), "tree", "--offline", "--locked", "--target", target,
                    "-e", "normal,build", "--prefix", "none", "--no-dedupe"], out)
        for line in tree.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[1].startswith("v"):
                needed.add("%s-%s" % (parts[0], parts[1][1:]))
    return needed


def stub(d):
    """A vendored crate reduced to its manifest and an empty lib.rs (resolution reads only the
    manifest; the package checksum stays, the file checksums go)."""
    with open(os.path.join(d, ".cargo-checksum.json")) as f:
        checksum = json.load(f)
    with open(os.path.join(d, "Cargo.toml")) as f:
        manifest = f.read()
    shutil.rmtree(d)
    os.makedirs(os.path.join(d, "src"))
    with open(os.path.join(d, "Cargo.toml"), "w") as f:
        f.write(manifest)
    open(os.path.join(d, "src", "lib.rs"), "w").close()
    with open(os.path.join(d, ".cargo-checksum.json"), "w") as f:
        json.dump({"files": {}, "package": checksum.get("package")}, f)


BUILD_MD = """# cfmpc from source

`cargo build --release --offline --locked` (Rust >= {rust_version}) builds `target/release/cfmpc`.
Cargo.toml is cargo's normalised manifest of the `depthgen-deploy` crate (`cargo package`), with
its Cargo.lock; every crate is vendored in `vendor/` (crates not built on Linux are stubs).
Protocol: PROTOCOL.md.
"""


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: vendor_cfmpc.py OUT_DIR")
    out = os.path.abspath(sys.argv[1])
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with tempfile.TemporaryDirectory() as work:
        unpack(packaged_crate(work), out)
    for required in ("Cargo.toml", "Cargo.lock", "src/bin/cfmpc.rs"):
        if not os.path.isfile(os.path.join(out, required)):
            sys.exit("vendor_cfmpc: the packaged crate has no %s" % required)
    with open(os.path.join(out, "Cargo.toml"), "rb") as f:
        manifest = tomllib.load(f)
    if "workspace" in manifest:
        sys.exit("vendor_cfmpc: the normalised manifest already has a [workspace] table")
    with open(os.path.join(out, "Cargo.toml"), "a") as f:
        f.write(standalone_tail())
    vendor(out)
    needed = needed_crates(out)
    vendor_dir = os.path.join(out, "vendor")
    stubbed = 0
    for name in sorted(os.listdir(vendor_dir)):
        if name not in needed:
            stub(os.path.join(vendor_dir, name))
            stubbed += 1
    with open(os.path.join(out, "BUILD.md"), "w") as f:
        f.write(BUILD_MD.format(rust_version=manifest["package"].get("rust-version", "?")))
    sys.stderr.write("cfmpc source: %d crates vendored, %d stubbed (not built on Linux)\n"
                     % (len(needed), stubbed))


if __name__ == "__main__":
    main()
