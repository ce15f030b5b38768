//! Paths read from files: a manifest entry is a plain file name or the manifest is refused,
//! so no command reads or writes outside the folders it was given.

use std::path::Path;

use super::{assert_refused, dataset, files_below};
use crate::cli::{run, tiny};

/// Sets `sequences[0].file` (and optionally the augmentation source) in a manifest file.
fn point_first_entry_at(manifest: &Path, file: &str) {
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(manifest).unwrap()).unwrap();
    m["sequences"][0]["file"] = serde_json::Value::String(file.into());
    std::fs::write(manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
}

#[test]
fn manifest_entries_that_leave_the_folder_are_refused_by_every_reader() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 1, 4);
    std::fs::copy(data.join("seq-00000.mcap"), dir.path().join("victim.mcap")).unwrap();
    for hostile in [
        "../victim.mcap",
        "/tmp/victim.mcap",
        "sub/seq.mcap",
        "..",
        "",
    ] {
        point_first_entry_at(&data.join("manifest.json"), hostile);
        let before = files_below(dir.path());
        let out = dir.path().join("out");
        let d = data.to_str().unwrap();
        for args in [
            vec!["augment", d, "--out", out.to_str().unwrap(), "--quiet"],
            vec!["stats", d],
            vec!["inspect", d, "--out", out.to_str().unwrap()],
            vec![
                "features",
                d,
                "--encoder-weights",
                crate::cli::REDUCED_ENCODER,
                "--quiet",
            ],
        ] {
            let o = run(&args);
            assert_refused(&o, &["manifest.json", "sequences[0].file"]);
        }
        assert_eq!(
            files_below(dir.path()),
            before,
            "{hostile:?}: files appeared"
        );
    }
}

#[test]
fn a_shard_manifest_cannot_make_merge_copy_outside_its_output() {
    let dir = tempfile::tempdir().unwrap();
    let shard = dir.path().join("s0");
    let o = run(&tiny(
        shard.to_str().unwrap(),
        &["--sequences", "1", "--frames", "3", "--shard", "0/1"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    point_first_entry_at(
        &shard.join("manifest.shard-0-of-1.json"),
        "../../victim.mcap",
    );
    let before = files_below(dir.path());
    let o = run(&[
        "merge",
        shard.to_str().unwrap(),
        "--out",
        dir.path().join("all").to_str().unwrap(),
    ]);
    assert_refused(&o, &["manifest.shard-0-of-1.json", "sequences[0].file"]);
    assert_eq!(files_below(dir.path()), before);
}

/// Links planted at the temporary names the commands write under (a key pair, a dataset's
/// manifest and sequence) are not written through: the files outside keep their bytes.
#[test]
fn no_command_writes_through_a_link_planted_at_its_temporary_file() {
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, b"precious").unwrap();
    let keys = dir.path().join("keys");
    std::fs::create_dir(&keys).unwrap();
    for name in ["depthgen.pub.tmp", "depthgen.key.tmp"] {
        symlink(&victim, keys.join(name)).unwrap();
    }
    let o = run(&["bundle", "keygen", "--out", keys.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(keys.join("depthgen.pub").is_file() && keys.join("depthgen.key").is_file());

    let data = dir.path().join("d");
    std::fs::create_dir(&data).unwrap();
    for name in ["manifest.json.tmp", "seq-00000.mcap.tmp"] {
        symlink(&victim, data.join(name)).unwrap();
    }
    let o = run(&tiny(
        data.to_str().unwrap(),
        &["--sequences", "1", "--frames", "4"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(data.join("manifest.json").is_file());
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
}
