use std::path::Path;

use depthgen_datasets::manifest::Shard;
use depthgen_datasets::{Manifest, SequenceReader};
use depthgen_gen::config::GenConfig;
use depthgen_gen::merge::merge;
use depthgen_gen::{GenError, RunOptions, generate};

fn tiny_config() -> GenConfig {
    let mut cfg = GenConfig {
        sequences: 3,
        frames: 24,
        seed: 11,
        ..GenConfig::default()
    };
    cfg.camera.width = 160;
    cfg.camera.height = 96;
    cfg
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| {
            e.file_name().to_string_lossy().ends_with(".mcap") || e.file_name() == "manifest.json"
        })
        .map(|e| {
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

#[test]
fn same_seed_gives_identical_bytes_and_other_seed_does_not() {
    let cfg = tiny_config();
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(&cfg, a.path(), &RunOptions::default()).unwrap();
    // Thread count is a run option: it must not change a byte.
    generate(
        &cfg,
        b.path(),
        &RunOptions {
            threads: 2,
            ..RunOptions::default()
        },
    )
    .unwrap();
    let fa = files(a.path());
    assert_eq!(fa.len(), 4);
    assert!(fa == files(b.path()), "same config, different bytes");
    let mut other = cfg.clone();
    other.seed += 1;
    generate(&other, c.path(), &RunOptions::default()).unwrap();
    assert_ne!(fa[1].1, files(c.path())[1].1);
}

#[test]
fn rerun_resumes_keeping_complete_sequences_and_redoing_broken_ones() {
    let cfg = tiny_config();
    let (reference, dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    generate(&cfg, reference.path(), &RunOptions::default()).unwrap();
    generate(&cfg, dir.path(), &RunOptions::default()).unwrap();
    // An interrupted run leaves a temp file and no manifest; a damaged file must be redone.
    std::fs::remove_file(dir.path().join("manifest.json")).unwrap();
    std::fs::remove_file(dir.path().join("seq-00001.mcap")).unwrap();
    std::fs::write(dir.path().join("seq-00001.mcap.tmp"), b"half a file").unwrap();
    let seq2 = dir.path().join("seq-00002.mcap");
    let bytes = std::fs::read(&seq2).unwrap();
    std::fs::write(&seq2, &bytes[..bytes.len() / 2]).unwrap();
    let report = generate(&cfg, dir.path(), &RunOptions::default()).unwrap();
    assert_eq!((report.reused, report.generated), (1, 2));
    assert!(!dir.path().join("seq-00001.mcap.tmp").exists());
    assert!(
        files(reference.path()) == files(dir.path()),
        "resumed dataset differs from one run"
    );
}

#[test]
fn shards_merged_equal_a_single_run() {
    let cfg = tiny_config();
    let (whole, s0, s1, merged) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(&cfg, whole.path(), &RunOptions::default()).unwrap();
    for (i, dir) in [&s0, &s1].into_iter().enumerate() {
        let run = RunOptions {
            shard: Some(Shard {
                index: i as u32,
                count: 2,
            }),
            ..RunOptions::default()
        };
        let report = generate(&cfg, dir.path(), &run).unwrap();
        assert!(
            report
                .manifest_path
                .ends_with(format!("manifest.shard-{i}-of-2.json"))
        );
    }
    // Shard 0 holds sequences 0 and 2, shard 1 sequence 1.
    assert!(
        s0.path().join("seq-00002.mcap").exists() && !s0.path().join("seq-00001.mcap").exists()
    );
    merge(
        &[s0.path().to_path_buf(), s1.path().to_path_buf()],
        merged.path(),
    )
    .unwrap();
    assert!(
        files(whole.path()) == files(merged.path()),
        "merged shards differ from one run"
    );
    // A missing shard is an error naming it.
    let e = merge(
        &[s0.path().to_path_buf()],
        tempfile::tempdir().unwrap().path(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("shard 1/2 is missing"), "{e}");
}

#[test]
fn manifest_and_reader_agree_with_the_flight() {
    let cfg = tiny_config();
    let dir = tempfile::tempdir().unwrap();
    let report = generate(&cfg, dir.path(), &RunOptions::default()).unwrap();
    let manifest = Manifest::read(&dir.path().join("manifest.json")).unwrap();
    assert_eq!(manifest, report.manifest);
    assert_eq!(manifest.seed, 11);
    assert_eq!(manifest.config["camera"]["width"], 160);
    assert_eq!(manifest.versions["mujoco"], "3.17.0");
    assert_eq!(
        (
            manifest.splits.train.len(),
            manifest.splits.val.len(),
            manifest.splits.test.len()
        ),
        (1, 1, 1)
    );
    for entry in &manifest.sequences {
        let mut reader = SequenceReader::open(&dir.path().join(&entry.file)).unwrap();
        assert_eq!(reader.len() as u32, entry.record.frames);
        let camera = reader.camera().unwrap();
        assert_eq!(camera, manifest.camera);
        let times = reader.frame_times_ns();
        // 60 Hz camera on a 2 ms physics step: frames 16 or 18 ms apart, never drifting.
        for (k, t) in times.iter().enumerate() {
            let ideal = k as f64 / 60.0 * 1e9;
            assert!(
                (*t as f64 - ideal) >= 0.0 && (*t as f64 - ideal) < 2e6,
                "frame {k} at {t}"
            );
        }
        let imu = reader.imu().unwrap();
        let motors = reader.motors().unwrap();
        assert!(imu.len() >= times.len() * 100 / 60 - 2, "IMU at 100 Hz");
        assert_eq!(imu.len(), motors.len());
        // At hover the accelerometer reads about +g along body z.
        let (_, first) = &imu[0];
        assert!((first.accel[2] - 9.81).abs() < 0.5, "{first:?}");
        let frame = reader.frame(reader.len() - 1).unwrap();
        assert_eq!(frame.rgb.len(), 160 * 96 * 3);
        assert_eq!(frame.depth.len(), 160 * 96);
        assert!(frame.depth.iter().all(|d| *d > 0.0));
        let states = reader.states().unwrap();
        assert_eq!(states.last().unwrap().1, frame.state);
        // Clearance in the state is the exact distance, never below the drone's radius unless it touched.
        if !entry.record.ended_by_contact {
            assert!(entry.record.stats.clearance_min_m > 0.1);
        }
    }
}

#[test]
fn bad_config_fails_before_any_work_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("never");
    let mut cfg = tiny_config();
    cfg.flight.max_speed_mps = 0.1;
    let e = generate(&cfg, &out, &RunOptions::default()).unwrap_err();
    assert!(matches!(e, GenError::Config(_)));
    assert!(e.to_string().contains("flight.max_speed_mps"), "{e}");
    assert!(!out.exists(), "a bad config must not create the output");
}
