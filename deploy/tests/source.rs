//! cfmpc's standalone source as the Jetson gets it: `scripts/cfmpc_source.sh` (the script
//! `make bundle` runs) vendors it, packs the tar and builds the unpacked tar offline with an
//! empty CARGO_HOME. A dependency added to deploy/Cargo.toml that the drone's source lacks fails
//! here, not on the drone.

use std::path::Path;
use std::process::Command;

#[test]
fn the_vendored_cfmpc_source_builds_offline_from_its_tar() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let tar = dir.path().join("cfmpc-src.tar");
    let out = Command::new("bash")
        .arg(root.join("scripts/cfmpc_source.sh"))
        .arg(&tar)
        // The check build's profile: dev is the quicker one, and what it proves (the manifest,
        // the lock and the vendored crates suffice offline) does not depend on the profile.
        .env("CFMPC_SRC_PROFILE", "dev")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let version = String::from_utf8_lossy(&out.stdout);
    assert!(
        version.starts_with(&format!("cfmpc {}", env!("CARGO_PKG_VERSION"))),
        "{version}"
    );
    assert!(stderr.contains("cfmpc-src.tar builds offline"), "{stderr}");
    assert!(!dir.path().join("cfmpc-src.tar.part").exists());
    let listing = Command::new("tar").arg("-tf").arg(&tar).output().unwrap();
    let names = String::from_utf8_lossy(&listing.stdout);
    for entry in [
        "cfmpc-src/Cargo.toml",
        "cfmpc-src/Cargo.lock",
        "cfmpc-src/.cargo/config.toml",
        "cfmpc-src/BUILD.md",
        "cfmpc-src/PROTOCOL.md",
        "cfmpc-src/src/bin/cfmpc.rs",
    ] {
        assert!(names.lines().any(|n| n == entry), "{entry} not in the tar");
    }
}
