//! Regression tests of `depthgen` on bad input, one module per class of failure, and the
//! property harness that drives the parsers with random and mutated input.

mod checksums;
mod errors;
pub(crate) mod fuzz;
mod importers;
mod numbers;
mod panics;
mod paths;
mod replaced;

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::cli::{run, tiny};

/// A tiny generated dataset `dir/name` (64x96, `frames` frames per sequence).
pub(crate) fn dataset(dir: &Path, name: &str, sequences: u32, frames: u32) -> PathBuf {
    let out = dir.join(name);
    let (s, f) = (sequences.to_string(), frames.to_string());
    let o = run(&tiny(
        out.to_str().unwrap(),
        &["--sequences", &s, "--frames", &f],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// The command failed as a CLI should: status 1, no panic, an error naming every `needle`.
pub(crate) fn assert_refused(o: &Output, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for needle in needles {
        assert!(stderr.contains(needle), "{needle:?} not in: {stderr}");
    }
}

/// Every file below `dir`, relative, sorted.
pub(crate) fn files_below(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}
