//! Embeds the MuJoCo library folder as RUNPATH so `depthgen` and its tests run without
//! LD_LIBRARY_PATH (the folder comes from `.cargo/config.toml`, filled by scripts/bootstrap.sh),
//! and records the git revision that bundles carry.
fn main() {
    // The git revision recorded in bundles (`unknown` outside a git checkout).
    println!("cargo::rerun-if-changed=.git/HEAD");
    println!("cargo::rerun-if-changed=.git/refs/heads");
    let revision = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo::rustc-env=DEPTHGEN_GIT_REVISION={revision}");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
