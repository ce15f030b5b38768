//! Readers check what the manifest promises (size, SHA-256, frame count): a sequence swapped for
//! another valid MCAP is named, not read as the original.

use super::{assert_refused, dataset};
use crate::cli::run;

#[test]
fn a_swapped_sequence_is_named_by_every_reader() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 2, 4);
    std::fs::copy(data.join("seq-00000.mcap"), data.join("seq-00001.mcap")).unwrap();
    let d = data.to_str().unwrap();
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    for args in [
        vec!["stats", d],
        vec!["stats", d, "--json"],
        vec!["inspect", d, "--out", o],
        vec!["augment", d, "--out", o, "--quiet"],
        vec![
            "features",
            d,
            "--encoder-weights",
            crate::cli::REDUCED_ENCODER,
            "--heads",
            "2",
            "--input",
            "70x98",
            "--quiet",
        ],
        vec![
            "train",
            "--data",
            d,
            "--out",
            o,
            "--encoder",
            "scratch",
            "--epochs",
            "1",
            "--quiet",
        ],
    ] {
        assert_refused(&run(&args), &["seq-00001.mcap"]);
    }
}

#[test]
fn stats_report_on_the_files_not_on_the_manifest_copy() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 1, 6);
    // Edit the manifest's copy of the statistics: stats must not repeat them.
    let path = data.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let counts = m["stats"]["distance_m"]["counts"].as_array().unwrap().len();
    m["stats"]["distance_m"]["counts"] = serde_json::json!(vec![1000; counts]);
    m["sequences"][0]["stats"]["speed_max_mps"] = serde_json::json!(99.0);
    std::fs::write(&path, serde_json::to_vec(&m).unwrap()).unwrap();
    let o = run(&["stats", data.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let total: u64 = json["distance_m"]["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(total, 6);
    let speed = json["sequences"][0]["speed_max_mps"].as_f64().unwrap();
    assert!(speed < 10.0, "{speed}");
}
