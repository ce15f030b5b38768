//! Embeds the MuJoCo library folder as RUNPATH so `depthgen` and its tests run without
//! LD_LIBRARY_PATH (the folder comes from `.cargo/config.toml`, filled by scripts/bootstrap.sh).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
