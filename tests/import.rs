//! `depthgen import` end to end: a small labeled set in, then every downstream command on the
//! imported dataset unchanged (stats, inspect, augment, features, train, eval).

use std::path::Path;

use depthgen_datasets::import::testdata::{
    LabeledFrames, synthetic_frame, write_labeled_mat, write_v5_mat,
};

use crate::cli::{REDUCED_ENCODER, run};

const W: usize = 96;
const H: usize = 64;

/// Twelve frames in four scenes; scenes 0-2 train, scene 3 test.
fn labeled_set(dir: &Path) -> (String, String) {
    let n = 12;
    let frames: Vec<(Vec<u8>, Vec<f32>)> =
        (0..n).map(|i| synthetic_frame(W, H, i, false)).collect();
    let raw: Vec<Vec<f32>> = (0..n).map(|i| synthetic_frame(W, H, i, true).1).collect();
    let set = LabeledFrames {
        width: W,
        height: H,
        rgb: frames.iter().map(|f| f.0.clone()).collect(),
        depths: frames.iter().map(|f| f.1.clone()).collect(),
        raw_depths: raw,
        scenes: (0..n).map(|i| format!("room_{:04}", i / 3)).collect(),
    };
    let mat = dir.join("nyu_depth_v2_labeled.mat");
    write_labeled_mat(&mat, &set, true).unwrap();
    let splits = dir.join("splits.mat");
    let train: Vec<f64> = (1..=9).map(f64::from).collect();
    write_v5_mat(
        &splits,
        &[("trainNdxs", &train), ("testNdxs", &[10.0, 11.0, 12.0])],
    )
    .unwrap();
    (
        mat.to_str().unwrap().to_string(),
        splits.to_str().unwrap().to_string(),
    )
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn an_imported_labeled_set_goes_through_every_downstream_command() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, splits) = labeled_set(dir.path());
    let data = dir.path().join("nyu");
    let d = data.to_str().unwrap();
    let said = ok(&[
        "import",
        "nyu-labeled",
        &mat,
        "--splits",
        &splits,
        "--out",
        d,
        "--val-fraction",
        "0.34",
        "--speed",
        "2",
    ]);
    assert!(
        said.contains("12 frames in 4 scenes (2 train, 1 val, 1 test"),
        "{said}"
    );
    let stats = ok(&["stats", d]);
    assert!(stats.contains("4"), "{stats}");
    let pics = dir.path().join("pics");
    ok(&[
        "inspect",
        d,
        "--out",
        pics.to_str().unwrap(),
        "--per-sequence",
        "1",
    ]);
    let names: Vec<String> = std::fs::read_dir(&pics)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.contains(&"histograms.png".to_string()), "{names:?}");
    assert_eq!(
        names.iter().filter(|n| n.contains("-frame-")).count(),
        4,
        "{names:?}"
    );
    assert!(
        !names.iter().any(|n| n.starts_with("map-")),
        "no world to map: {names:?}"
    );
    let aug = dir.path().join("aug");
    ok(&[
        "augment",
        d,
        "--out",
        aug.to_str().unwrap(),
        "--ops",
        "gray",
        "--quiet",
    ]);
    let augmented = depthgen_datasets::Manifest::read(&aug.join("manifest.json")).unwrap();
    assert_eq!(augmented.sequences.len(), 8);
    assert_eq!(
        augmented.splits.test.len(),
        2,
        "copies stay in their scene's split"
    );
    ok(&[
        "features",
        d,
        "--encoder-weights",
        REDUCED_ENCODER,
        "--heads",
        "2",
        "--input",
        "56x84",
        "--quiet",
    ]);
    let run_dir = dir.path().join("run");
    let r = run_dir.to_str().unwrap();
    ok(&[
        "train",
        "--data",
        d,
        "--out",
        r,
        "--history",
        "2",
        "--batch",
        "4",
        "--epochs",
        "1",
        "--quiet",
    ]);
    let eval = ok(&["eval", "--run", r, "--data", d, "--split", "test"]);
    assert!(
        eval.contains("(3 windows)"),
        "every still is a window: {eval}"
    );
    assert!(eval.contains("standard depth metrics over"), "{eval}");
    assert!(eval.contains("Depth-Anything-S"), "{eval}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("eval-test.json")).unwrap()).unwrap();
    let cells = json["metrics"]["depth"]["cells"].as_u64().unwrap();
    assert!(cells > 0 && cells <= 3 * 28, "{cells}");
    assert_eq!(json["published_depth_anything_s_nyu"]["delta1"], 0.961);
    // The scratch baseline trains on the imported RGB too.
    let scratch = dir.path().join("scratch");
    ok(&[
        "train",
        "--data",
        d,
        "--out",
        scratch.to_str().unwrap(),
        "--encoder",
        "scratch",
        "--batch",
        "4",
        "--epochs",
        "1",
        "--quiet",
    ]);
}

#[test]
fn import_names_missing_and_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, _) = labeled_set(dir.path());
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    let missing = dir.path().join("nope.mat");
    let root = dir.path().to_str().unwrap();
    let no_folder = dir.path().join("none");
    let cases: [(Vec<&str>, &str); 6] = [
        (
            vec!["nyu-labeled", &mat, "--splits", missing.to_str().unwrap()],
            "nope.mat",
        ),
        (vec!["rgbd", root, "--fx", "500"], "--depth-scale"),
        (vec!["bts", no_folder.to_str().unwrap()], "no such folder"),
        (
            vec!["nyu-labeled", &mat, "--splits", &mat, "--speed", "-1"],
            "speed",
        ),
        (
            vec![
                "nyu-labeled",
                &mat,
                "--splits",
                &mat,
                "--compression-level",
                "20",
            ],
            "--compression-level: compression level 20 is outside -7..=19 for Zstd",
        ),
        (
            vec![
                "nyu-labeled",
                &mat,
                "--splits",
                &mat,
                "--compression",
                "lz4",
                "--compression-level",
                "-1",
            ],
            "outside 0..=12 for Lz4",
        ),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["import"];
        args.extend_from_slice(&extra);
        args.extend_from_slice(&["--out", o]);
        let e = run(&args);
        let err = String::from_utf8_lossy(&e.stderr);
        assert!(!e.status.success(), "{extra:?} succeeded");
        assert!(err.contains(needle), "{extra:?}: {err}");
    }
    assert!(!out.join("manifest.json").exists());
}

/// `depthgen bench --only import` runs the import benchmark end to end and prints one JSON line
/// whose figures add up (a kept synthetic set is reused by a second `import bench`).
#[test]
fn the_bench_command_prints_the_import_figures() {
    let line = ok(&["bench", "--only", "import", "--import-frames", "6"]);
    let v: serde_json::Value = serde_json::from_str(line.trim()).expect("one JSON line");
    assert_eq!(v["bench"], "import_nyu_labeled");
    assert_eq!(v["frames"], 6);
    let (fps, seconds) = (
        v["frames_per_s"].as_f64().unwrap(),
        v["import_s"].as_f64().unwrap(),
    );
    assert!(seconds > 0.0 && (fps * seconds - 6.0).abs() < 1e-6, "{v}");
    assert!(v["dataset_bytes_per_frame"].as_f64().unwrap() > 0.0);
    assert_eq!(v["synthetic_reused"], false);
    // The import default: zstd's fast level.
    assert_eq!(v["compression_level"], -1);
    // The process's CPU time (Linux): at least nothing, at most every core busy all along.
    let cores = std::thread::available_parallelism().map_or(64, std::num::NonZero::get) as f64;
    let cpu_ms = v["cpu_ms_per_frame"].as_f64().expect("cpu_ms_per_frame");
    let busy = v["cores_busy"].as_f64().expect("cores_busy");
    assert!(cpu_ms >= 0.0 && (0.0..=cores + 0.5).contains(&busy), "{v}");
    assert!((cpu_ms * 6.0 / 1e3 / seconds - busy).abs() < 1e-6, "{v}");

    let dir = tempfile::tempdir().unwrap();
    let keep = dir.path().to_str().unwrap();
    let args = ["import", "bench", "--frames", "3", "--keep", keep];
    let first: serde_json::Value = serde_json::from_str(ok(&args).trim()).unwrap();
    let second: serde_json::Value = serde_json::from_str(ok(&args).trim()).unwrap();
    assert_eq!(
        (&first["synthetic_reused"], &second["synthetic_reused"]),
        (&false.into(), &true.into())
    );
    assert_eq!(
        first["dataset_bytes_per_frame"],
        second["dataset_bytes_per_frame"]
    );
    // Another frame count writes the set again.
    let other = ["import", "bench", "--frames", "4", "--keep", keep];
    let third: serde_json::Value = serde_json::from_str(ok(&other).trim()).unwrap();
    assert_eq!(third["synthetic_reused"], false);
}

/// Raw depth with holes is counted per frame in the record (hand-made shares: a quarter of the
/// columns at 0, half the rows negative); a frame with no valid pixel at all (NaN everywhere,
/// as a `rawDepths` of the wrong sign or units reads) is refused naming it, and nothing is left.
#[test]
fn missing_depth_is_counted_per_frame_and_a_frame_without_any_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<(Vec<u8>, Vec<f32>)> =
        (0..4).map(|i| synthetic_frame(W, H, i, false)).collect();
    assert!(
        frames
            .iter()
            .all(|f| f.1.iter().all(|d| d.is_finite() && *d > 0.0))
    );
    let mut raw: Vec<Vec<f32>> = frames.iter().map(|f| f.1.clone()).collect();
    for r in 0..H {
        raw[0][r * W..r * W + W / 4].fill(0.0);
    }
    raw[2][..(H / 2) * W].fill(-1.0);
    raw[3].fill(f32::NAN);
    let set = |raw: Vec<Vec<f32>>| LabeledFrames {
        width: W,
        height: H,
        rgb: frames.iter().map(|f| f.0.clone()).collect(),
        depths: frames.iter().map(|f| f.1.clone()).collect(),
        raw_depths: raw,
        scenes: ["room_0000", "room_0000", "room_0001", "room_0001"]
            .map(String::from)
            .to_vec(),
    };
    let mat = dir.path().join("nyu_depth_v2_labeled.mat");
    let splits = dir.path().join("splits.mat");
    write_v5_mat(
        &splits,
        &[("trainNdxs", &[1.0, 2.0]), ("testNdxs", &[3.0, 4.0])],
    )
    .unwrap();
    let out = dir.path().join("o");
    let args = [
        "import",
        "nyu-labeled",
        mat.to_str().unwrap(),
        "--splits",
        splits.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];

    write_labeled_mat(&mat, &set(raw.clone()), true).unwrap();
    let o = run(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    let pixels = format!("none of its {} pixels has depth", W * H);
    assert!(
        err.contains("nyu_depth_v2_labeled.mat#4") && err.contains(&pixels),
        "{err}"
    );
    assert!(!out.join("manifest.json").exists());

    raw[3] = frames[3].1.clone();
    write_labeled_mat(&mat, &set(raw), true).unwrap();
    let stdout = ok(&args);
    assert!(
        stdout.contains("depth missing in 18.8% of the pixels (worst scene: room_0001, 25.0%"),
        "{stdout}"
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let shares: Vec<(String, Vec<f64>)> = manifest["sequences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let import = &s["import"];
            let shares = import["missing_depth"].as_array().unwrap();
            let shares = shares.iter().map(|v| v.as_f64().unwrap()).collect();
            (import["scene"].as_str().unwrap().to_owned(), shares)
        })
        .collect();
    assert_eq!(
        shares,
        [
            ("room_0000".to_owned(), vec![0.25, 0.0]),
            ("room_0001".to_owned(), vec![0.5, 0.0])
        ]
    );
}
