//! `depthgen import rosbag` on bags it did not write: recordings as a RealSense + PX4 rig makes
//! them, written by PyPI rosbags and Pillow (`tests/scripts/sensor_bag.py`), and hostile bags.

use std::path::Path;
use std::process::Command;

use depthgen_datasets::SequenceReader;

use crate::cli::{peer_python, run, tiny};

const GRID_COLS: usize = 7;

/// The grid cells sensor_bag.py punches holes in (row, col), and how.
const FULL_HOLE: usize = 0; // cell (0, 0): every pixel
const MOSTLY_HOLE: usize = 3 * GRID_COLS + 6; // cell (3, 6): nine pixels in ten
const SPARSE_HOLE: usize = GRID_COLS + 3; // cell (1, 3): one pixel in seven

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A recording written by rosbags from a depthgen flight (`variant`: storage, colour, depth,
/// odometry as sensor_bag.py takes them), imported.
fn import_sensor_bag(dir: &Path, src: &Path, variant: [&str; 4]) -> std::path::PathBuf {
    let [storage, color, depth, odometry] = variant;
    let name = variant.join("-");
    let bag = dir.join(format!("bag-{name}"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/sensor_bag.py");
    let o = Command::new(peer_python())
        .arg(script)
        .args([src, &bag])
        .args(["--storage", storage, "--color", color, "--depth", depth])
        .args(["--odometry", odometry])
        .output()
        .unwrap();
    ok(&o);
    let out = dir.join(format!("back-{name}"));
    let o = run(&[
        "import",
        "rosbag",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    ok(&o);
    out
}

/// A generated one-sequence dataset of `frames` frames in `dir/d`, converted to a rosbag2 bag
/// (`extra`: convert's flags); the dataset and the bag folder.
fn converted_flight(
    dir: &Path,
    frames: &str,
    extra: &[&str],
) -> (std::path::PathBuf, std::path::PathBuf) {
    let data = dir.join("d");
    ok(&run(&tiny(
        data.to_str().unwrap(),
        &["--sequences", "1", "--frames", frames],
    )));
    let bags = dir.join("bags");
    let mut convert = vec![
        "convert",
        data.to_str().unwrap(),
        "--to",
        "rosbag2",
        "--out",
        bags.to_str().unwrap(),
    ];
    convert.extend_from_slice(extra);
    ok(&run(&convert));
    (data, bags.join("seq-00000"))
}

/// Bags as a drone records them, written by an independent writer and codecs (bgr8 or JPEG
/// colour, 16UC1 or compressedDepth PNG depth with holes, nav_msgs or PX4 odometry, MCAP or
/// sqlite3, rosbag2's zstd file compression): the import gives gen's own labels on every cell
/// with enough depth, marks the holed cells unmeasured, and recovers the poses through PX4's
/// NED / FRD frames.
#[test]
fn recordings_written_by_rosbags_import_to_gens_labels_on_every_measured_cell() {
    let dir = tempfile::tempdir().unwrap();
    let (data, src) = converted_flight(dir.path(), "150", &["--depth-encoding", "32fc1"]);
    for variant in [
        ["mcap", "bgr8", "16uc1", "nav"],
        ["sqlite3", "jpeg", "png", "px4"],
        ["sqlite3-zstd", "bgr8", "png", "nav"],
    ] {
        let back = import_sensor_bag(dir.path(), &src, variant);
        let mut original = SequenceReader::open(&data.join("seq-00000.mcap")).unwrap();
        let mut imported = SequenceReader::open(&back.join("seq-00000.mcap")).unwrap();
        assert_eq!(imported.len(), original.len(), "{variant:?}");
        let px4 = variant[3] == "px4";
        let (mut rgb_err, mut pixels) = (0u64, 0u64);
        for k in 0..original.len() {
            let (a, b) = (original.frame(k).unwrap(), imported.frame(k).unwrap());
            rgb_err += a
                .rgb
                .iter()
                .zip(&b.rgb)
                .map(|(x, y)| u64::from(x.abs_diff(*y)))
                .sum::<u64>();
            pixels += a.rgb.len() as u64;
            if variant[1] == "bgr8" {
                assert_eq!(a.rgb, b.rgb, "bgr8 is lossless");
            }
            // PX4 carries float32: position to ~1e-5 m at these ranges, attitude to ~1e-7 rad.
            let (p_tol, v_tol, angle_tol) = if px4 {
                (1e-4, 1e-4, 1e-5)
            } else {
                (1e-12, 1e-9, 1e-9)
            };
            for i in 0..3 {
                assert!((a.state.p[i] - b.state.p[i]).abs() < p_tol, "{variant:?} p");
                assert!((a.state.v[i] - b.state.v[i]).abs() < v_tol, "{variant:?} v");
            }
            let (la, lb) = (&a.labels, &b.labels);
            assert!(
                (la.pitch_rad - lb.pitch_rad).abs() < angle_tol,
                "{variant:?} pitch"
            );
            let valid = lb
                .grid_valid
                .clone()
                .expect("an import marks measured cells");
            assert!(
                !valid[FULL_HOLE] && !valid[MOSTLY_HOLE],
                "{variant:?} {valid:?}"
            );
            for (cell, (x, y)) in la.grid_m.iter().zip(&lb.grid_m).enumerate() {
                if cell == FULL_HOLE || cell == MOSTLY_HOLE {
                    continue;
                }
                assert!(valid[cell], "{variant:?} cell {cell} has depth: {valid:?}");
                if cell == SPARSE_HOLE {
                    // The minimum of a subset: never nearer than the whole cell's.
                    assert!(*y >= x - 1e-3, "{variant:?} sparse cell {x} -> {y}");
                } else {
                    assert!((x - y).abs() <= 1e-3, "{variant:?} cell {cell}: {x} vs {y}");
                }
            }
        }
        let mean_err = rgb_err as f64 / pixels as f64;
        let bound = if variant[1] == "jpeg" { 4.0 } else { 0.0 };
        assert!(
            mean_err <= bound,
            "{variant:?}: colour off by {mean_err} a channel"
        );
        let manifest = std::fs::read_to_string(back.join("manifest.json")).unwrap();
        assert!(manifest.contains("\"rosbag\""), "{manifest}");
        if variant[0].ends_with("-zstd") {
            // The compressed file is the recorded source; its inflated copy is gone.
            assert!(manifest.contains(".db3.zstd"), "{manifest}");
            assert!(!back.join(".rosbag-inflated").exists());
        }
    }
}

/// A hostile bag through the CLI: a clear error naming the file, exit status 1, and nothing
/// written (no --out folder, nothing beside the bag).
#[test]
fn a_cut_bag_is_refused_by_name_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bag) = converted_flight(dir.path(), "20", &[]);
    let file = bag.join("seq-00000_0.mcap");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let before: Vec<_> = std::fs::read_dir(&bag)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    let out = dir.path().join("out");
    let o = run(&[
        "import",
        "rosbag",
        bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("seq-00000_0.mcap"), "{stderr}");
    assert!(!out.exists());
    let after: Vec<_> = std::fs::read_dir(&bag)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(before, after);
}

/// `depthgen bench --only rosbag`: the import of the 10 s, 30 Hz, 640x480 sample recording
/// against real time, and the sample kept for the rosbags anchor reads back with the rosbags
/// anchor script itself.
#[test]
fn the_rosbag_bench_times_the_sample_recording_and_keeps_it_for_the_anchor() {
    let dir = tempfile::tempdir().unwrap();
    let keep = dir.path().join("rb");
    let o = run(&[
        "bench",
        "--only",
        "rosbag",
        "--rosbag-keep",
        keep.to_str().unwrap(),
    ]);
    ok(&o);
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).expect("one JSON line");
    assert_eq!(v["bench"], "import_rosbag");
    assert_eq!(
        (v["frames"].as_u64(), v["recording_s"].as_f64()),
        (Some(300), Some(10.0))
    );
    let x = v["x_real_time"].as_f64().unwrap();
    assert!(
        (x * v["import_s"].as_f64().unwrap() - 10.0).abs() < 1e-6,
        "{v}"
    );
    let bag = keep.join("recording_0.mcap");
    assert!(
        v["anchor"]
            .as_str()
            .unwrap()
            .ends_with(bag.to_str().unwrap()),
        "{v}"
    );
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/anchors/rosbags_read_bench.py");
    let o = Command::new(peer_python())
        .arg(script)
        .arg(&bag)
        .output()
        .unwrap();
    ok(&o);
    let a: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // 300 colour, 300 depth, 300 camera infos, 1001 odometry samples, the mount.
    assert_eq!(
        (a["images"].as_u64(), a["messages"].as_u64()),
        (Some(600), Some(1901)),
        "{a}"
    );
}

/// A RealSense recording (640 x 480, 55 degrees across) resampled to a generated dataset's
/// narrower camera (`--camera-like`): the generated camera and label model, the grid at the
/// hand-derived depths of the sample's wall and pillar, and the two train together
/// (`train --data SIM --data REAL --init`) and evaluate on the real set.
#[test]
fn a_recording_resampled_to_a_generated_camera_fine_tunes_beside_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    std::fs::write(p("cam.toml"), "[camera]\nfovy_deg = 36.0\n").unwrap();
    ok(&run(&tiny(
        &p("sim"),
        &[
            "--sequences",
            "2",
            "--frames",
            "12",
            "--config",
            &p("cam.toml"),
        ],
    )));
    ok(&run(&[
        "bench",
        "--only",
        "rosbag",
        "--rosbag-keep",
        &p("rb"),
    ]));
    let bag = p("rb/recording_0.mcap");
    ok(&run(&[
        "import",
        "rosbag",
        &bag,
        "--out",
        &p("real"),
        "--camera-like",
        &p("sim"),
        "--quiet",
    ]));
    let manifest = |name: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.path().join(name).join("manifest.json")).unwrap())
            .unwrap()
    };
    let (sim, real) = (manifest("sim"), manifest("real"));
    assert_eq!(real["camera"], sim["camera"]);
    assert_eq!(real["collision_model"], sim["collision_model"]);
    // Frame 60 (2 s at 30 Hz, 2 m/s): the wall at 12 - 4 = 8 m, z growing 1 mm a source row, the
    // pillar (source columns 353..415 -> target columns 53..63: grid columns 3 and 4) at 4 m.
    // Target row 0 starts at source row 42 ((0 - 32) / 98.49 * 608 + 240 = 42.45, first centre
    // at 42.5).
    let mut reader = SequenceReader::open(&dir.path().join("real/seq-00000.mcap")).unwrap();
    let f = reader.frame(60).unwrap();
    let grid = &f.labels.grid_m;
    for row in 0..4 {
        for col in [3, 4] {
            assert!((grid[row * GRID_COLS + col] - 4.0).abs() < 1e-3, "{grid:?}");
        }
    }
    assert!((grid[0] - 8.042).abs() < 1e-3, "{grid:?}");
    assert!((f.labels.forward_speed_mps - 2.0).abs() < 1e-6);
    let train = |data: &[&str], out: &str, extra: &[&str]| {
        let mut a = vec![
            "train",
            "--out",
            out,
            "--encoder",
            "scratch",
            "--scratch-features",
            "4x6",
        ];
        for d in data {
            a.extend(["--data", d]);
        }
        a.extend(["--history", "2", "--batch", "4", "--epochs", "1", "--quiet"]);
        a.extend_from_slice(extra);
        run(&a)
    };
    let (sim_dir, real_dir, run0, run1) = (p("sim"), p("real"), p("run0"), p("run1"));
    ok(&train(&[&sim_dir], &run0, &[]));
    ok(&train(&[&sim_dir, &real_dir], &run1, &["--init", &run0]));
    let o = run(&[
        "eval", "--run", &run1, "--data", &real_dir, "--split", "train", "--quiet",
    ]);
    ok(&o);
    // Without --camera-like the real camera differs, and mixing is refused by name.
    ok(&run(&[
        "import",
        "rosbag",
        &bag,
        "--out",
        &p("real-raw"),
        "--quiet",
    ]));
    let o = train(&[&sim_dir, &p("real-raw")], &p("run2"), &[]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("the camera differs"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
