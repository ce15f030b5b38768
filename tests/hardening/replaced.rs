//! Data is never replaced without a word: shrinking, other settings, writing into an input,
//! two jobs on one folder.

use std::collections::BTreeMap;
use std::path::Path;

use super::{assert_refused, dataset};
use crate::cli::{run, tiny};

fn sequence_bytes(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".mcap"))
        .map(|e| {
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

#[test]
fn growing_keeps_sequences_shrinking_needs_force_and_other_settings_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let grown = dataset(dir.path(), "grown", 2, 4);
    let d = grown.to_str().unwrap();
    let first = sequence_bytes(&grown);
    // Growing: the count is not part of a sequence's identity, so both files stay as they are
    // and the dataset equals one generated at 3 sequences directly.
    assert!(
        run(&tiny(d, &["--sequences", "3", "--frames", "4"]))
            .status
            .success()
    );
    let after = sequence_bytes(&grown);
    assert_eq!(after.len(), 3);
    for (name, bytes) in &first {
        assert_eq!(&after[name], bytes, "{name} was rewritten");
    }
    let direct = dataset(dir.path(), "direct", 3, 4);
    assert_eq!(sequence_bytes(&direct), after);
    // Shrinking is refused, then done with --force (extra files removed).
    let o = run(&tiny(d, &["--sequences", "1", "--frames", "4"]));
    assert_refused(&o, &["seq-00001.mcap", "--force"]);
    assert_eq!(sequence_bytes(&grown).len(), 3);
    let o = run(&tiny(d, &["--sequences", "1", "--frames", "4", "--force"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        sequence_bytes(&grown).keys().collect::<Vec<_>>(),
        ["seq-00000.mcap"]
    );
    // Other settings name the setting that changed.
    let o = run(&tiny(
        d,
        &["--sequences", "1", "--frames", "4", "--seed", "9"],
    ));
    assert_refused(&o, &["seed: 0 -> 9", "--force"]);
}

#[test]
fn augment_and_merge_refuse_to_write_into_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 1, 3);
    let manifest = std::fs::read(data.join("manifest.json")).unwrap();
    let o = run(&[
        "augment",
        data.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
        "--quiet",
    ]);
    assert_refused(&o, &["source dataset"]);
    assert_eq!(std::fs::read(data.join("manifest.json")).unwrap(), manifest);
    let shards: Vec<_> = (0..2)
        .map(|i| {
            let s = dir.path().join(format!("s{i}"));
            let shard = format!("{i}/2");
            let o = run(&tiny(
                s.to_str().unwrap(),
                &["--sequences", "2", "--frames", "3", "--shard", &shard],
            ));
            assert!(o.status.success());
            s
        })
        .collect();
    let o = run(&[
        "merge",
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        shards[0].to_str().unwrap(),
    ]);
    assert_refused(&o, &["one of several inputs"]);
    assert!(!shards[0].join("seq-00001.mcap").exists());
}

#[test]
fn a_second_job_on_a_locked_folder_fails_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    std::fs::create_dir_all(&out).unwrap();
    let _held = depthgen_datasets::fsio::FolderLock::acquire(&out).unwrap();
    let o = run(&tiny(
        out.to_str().unwrap(),
        &["--sequences", "1", "--frames", "3"],
    ));
    assert_refused(&o, &["another depthgen job"]);
    assert!(!out.join("seq-00000.mcap").exists());
}
