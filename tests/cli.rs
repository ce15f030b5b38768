use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use depthgen_datasets::{Manifest, SequenceReader};

pub(crate) fn depthgen() -> Command {
    Command::new(env!("CARGO_BIN_EXE_depthgen"))
}

pub(crate) fn run(args: &[&str]) -> Output {
    depthgen().args(args).output().expect("depthgen runs")
}

pub(crate) fn tiny<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "gen", "--out", out, "--height", "64", "--width", "96", "--quiet",
    ];
    args.extend_from_slice(extra);
    args
}

#[test]
fn help_lists_subcommands_and_each_has_an_example() {
    let out = run(&["--help"]);
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in ["gen", "world", "merge", "fly", "export", "bundle"] {
        assert!(text.contains(sub), "{text}");
        let sub_help = run(&[sub, "--help"]);
        assert!(
            String::from_utf8_lossy(&sub_help.stdout).contains("Example"),
            "{sub} --help has no example"
        );
    }
}

#[test]
fn gen_writes_a_dataset_whose_every_topic_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    let o = run(&tiny(
        out.to_str().unwrap(),
        &["--sequences", "2", "--frames", "20", "--seed", "5"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest = Manifest::read(&out.join("manifest.json")).unwrap();
    assert_eq!(manifest.sequences.len(), 2);
    for entry in &manifest.sequences {
        let path = out.join(&entry.file);
        SequenceReader::verify(&path).unwrap();
        let mut r = SequenceReader::open(&path).unwrap();
        for topic in [
            "/camera/image",
            "/camera/depth",
            "/camera/depth_exact",
            "/camera/calibration",
            "/tf",
            "/drone/state",
            "/drone/imu",
            "/drone/motors",
        ] {
            assert!(
                !r.raw_messages(topic).unwrap().is_empty(),
                "{topic} is empty"
            );
        }
        assert_eq!(r.len(), 20);
        let f = r.frame(10).unwrap();
        assert_eq!((f.width, f.height), (96, 64));
    }
}

#[test]
fn unknown_config_key_fails_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("gen.toml");
    std::fs::write(&cfg, "sequences = 2\n[flight]\nmax_sped_mps = 2.0\n").unwrap();
    let out = dir.path().join("d");
    let o = run(&[
        "gen",
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("max_sped_mps") && err.contains("gen.toml"),
        "{err}"
    );
    assert!(!out.exists());
    let o = run(&["gen", "--out", out.to_str().unwrap(), "--height", "3"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("camera.height"));
    let o = run(&["gen", "--out", out.to_str().unwrap(), "--shard", "2/2"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--shard"));
}

fn sequence_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| {
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn killed_run_resumes_to_the_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (reference, resumed) = (dir.path().join("ref"), dir.path().join("resumed"));
    let extra = ["--sequences", "4", "--frames", "90", "--seed", "9"];
    assert!(
        run(&tiny(reference.to_str().unwrap(), &extra))
            .status
            .success()
    );
    let mut child = depthgen()
        .args(tiny(resumed.to_str().unwrap(), &extra))
        .spawn()
        .unwrap();
    // Kill it once the first sequence is complete and the second is under way.
    let started = Instant::now();
    while !resumed.join("seq-00000.mcap").exists() && started.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !resumed.join("manifest.json").exists(),
        "the run finished before it was killed"
    );
    let o = run(&tiny(resumed.to_str().unwrap(), &extra));
    assert!(o.status.success());
    assert!(
        sequence_files(&reference) == sequence_files(&resumed),
        "resumed dataset differs"
    );
}

#[test]
fn world_writes_mjcf_that_mujoco_loads() {
    let dir = tempfile::tempdir().unwrap();
    let xml = dir.path().join("w.xml");
    for args in [vec!["--family", "warehouse"], vec!["--with-drone"]] {
        let mut full = vec!["world", "--seed", "3", "--out", xml.to_str().unwrap()];
        full.extend(args);
        assert!(run(&full).status.success());
        let text = std::fs::read_to_string(&xml).unwrap();
        assert!(text.starts_with("<mujoco"));
        mujoco_rs::prelude::MjModel::from_xml(&xml).expect("MuJoCo loads the world");
    }
}

#[test]
fn stats_and_inspect_describe_a_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    assert!(
        run(&tiny(
            out.to_str().unwrap(),
            &["--sequences", "2", "--frames", "30"]
        ))
        .status
        .success()
    );
    let o = run(&["stats", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success());
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let counts: u64 = json["distance_m"]["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(counts, 60);
    assert_eq!(json["sequences"].as_array().unwrap().len(), 2);
    let table = String::from_utf8(run(&["stats", out.to_str().unwrap()]).stdout).unwrap();
    assert!(table.contains("collision probability") && table.contains("per sequence"));

    let pics = dir.path().join("pics");
    let o = run(&[
        "inspect",
        out.to_str().unwrap(),
        "--seq",
        "1",
        "--frames",
        "3..5",
        "--out",
        pics.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in [
        "histograms.png",
        "map-seq-00001.png",
        "seq-00001-frame-00003.png",
        "seq-00001-frame-00004.png",
    ] {
        let bytes = std::fs::read(pics.join(name)).unwrap_or_else(|_| panic!("{name} missing"));
        assert_eq!(&bytes[1..4], b"PNG");
    }
    assert!(!pics.join("map-seq-00000.png").exists());
    let o = run(&[
        "inspect",
        dir.path().join("nothing").to_str().unwrap(),
        "--out",
        pics.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("manifest.json"));
}

#[test]
fn nmpc_sim_writes_the_reference_csv_and_timings() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("ramp.csv");
    let scenario = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/tests/fixtures/nmpc/ramp.json"
    );
    let o = run(&[
        "nmpc",
        "sim",
        "--scenario",
        scenario,
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        summary["median_solve_us"].as_f64().unwrap() > 0.0 && summary["p99_solve_us"].is_number()
    );
    let ours = depthgen_deploy::nmpc::scenario::parse_csv(&std::fs::read_to_string(&csv).unwrap())
        .unwrap();
    let acados = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/tests/fixtures/nmpc/ramp.acados.csv"
    );
    let reference =
        depthgen_deploy::nmpc::scenario::parse_csv(&std::fs::read_to_string(acados).unwrap())
            .unwrap();
    assert_eq!(ours.len(), reference.len());
    for (a, b) in ours.iter().zip(&reference) {
        assert!((1..4).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt() < 1e-5);
    }
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"name":"x","steps":1,"x0":{"p":[0,0,0],"v":[0,0,0],"q":[1,0,0,0],"w":[0,0,0]},"reference":{"kind":"step","p":[0,0,0]},"plant_hz":5}"#).unwrap();
    let o = run(&[
        "nmpc",
        "sim",
        "--scenario",
        bad.to_str().unwrap(),
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("plant_hz"));
}

pub(crate) fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) {
    let mut png = Vec::new();
    depthgen_datasets::image::encode_png_rgb(
        rgb,
        w,
        h,
        depthgen_datasets::image::PngLevel::Fast,
        &mut png,
    )
    .unwrap();
    std::fs::write(path, png).unwrap();
}

#[test]
fn augment_apply_matches_the_torchvision_fixtures() {
    let dir = tempfile::tempdir().unwrap();
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/augment/tests/fixtures");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{fixtures}/cases.json")).unwrap())
            .unwrap();
    let blob = std::fs::read(format!("{fixtures}/cases.bin")).unwrap();
    let (input, output) = (dir.path().join("in.png"), dir.path().join("out.png"));
    let mut checked = 0;
    for case in meta["cases"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["input"] == "extremes17x23")
    {
        let (w, h) = (
            case["width"].as_u64().unwrap() as u32,
            case["height"].as_u64().unwrap() as u32,
        );
        let n = (w * h * 3) as usize;
        let at = |k: &str| case[k].as_u64().unwrap() as usize;
        write_png(
            &input,
            w,
            h,
            &blob[at("input_offset")..at("input_offset") + n],
        );
        let op = case["op"].as_str().unwrap();
        let mut args: Vec<String> = vec![
            "augment".into(),
            "apply".into(),
            input.display().to_string(),
            output.display().to_string(),
            "--op".into(),
            op.into(),
        ];
        for (k, v) in case["params"].as_object().unwrap() {
            args.push(format!("--{k}"));
            args.push(v.to_string());
        }
        let o = depthgen().args(&args).output().unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let (_, _, ours) =
            depthgen_datasets::image::decode_png_rgb(&std::fs::read(&output).unwrap()).unwrap();
        let expected = &blob[at("output_offset")..at("output_offset") + n];
        let max = ours
            .iter()
            .zip(expected)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(max <= 1, "{op} {}: differs by {max}", case["params"]);
        checked += 1;
    }
    assert!(checked >= 30);
    let o = run(&[
        "augment",
        "apply",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--op",
        "hue",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--factor"));
}

#[test]
fn augment_expands_a_dataset_keeping_depth_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let (src, aug, again) = (
        dir.path().join("src"),
        dir.path().join("aug"),
        dir.path().join("again"),
    );
    assert!(
        run(&tiny(
            src.to_str().unwrap(),
            &["--sequences", "3", "--frames", "12"]
        ))
        .status
        .success()
    );
    for out in [&aug, &again] {
        let o = run(&[
            "augment",
            src.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--seed",
            "4",
            "--quiet",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(
        sequence_files(&aug) == sequence_files(&again),
        "augmentation is not deterministic"
    );
    let m = Manifest::read(&aug.join("manifest.json")).unwrap();
    assert_eq!(m.sequences.len(), 15, "originals + 4 ops");
    assert_eq!(
        m.splits.test.len(),
        5,
        "augmented copies stay in their world's split"
    );
    for e in m
        .sequences
        .iter()
        .filter(|e| e.record.augmentation.is_some())
    {
        let a = e.record.augmentation.as_ref().unwrap();
        let mut copy = SequenceReader::open(&aug.join(&e.file)).unwrap();
        let mut source = SequenceReader::open(&src.join(&a.source_file)).unwrap();
        let params = copy.raw_messages("/augment").unwrap();
        assert_eq!(params.len(), 12);
        for k in [0, 11] {
            let (fc, fs) = (copy.frame(k).unwrap(), source.frame(k).unwrap());
            assert_eq!(
                fc.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
                fs.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(fc.labels, fs.labels);
            assert_eq!(fc.state, fs.state);
        }
        // Every frame is its source frame with the recorded parameters applied (exact: PNG is
        // lossless), and the op changed at least one frame.
        let op = a.policy["op"].as_str().unwrap();
        let mut changed = 0;
        for (k, (_, json)) in params.iter().enumerate() {
            let p: depthgen_augment::AugmentParams = serde_json::from_slice(json).unwrap();
            let (fc, fs) = (copy.frame(k).unwrap(), source.frame(k).unwrap());
            let src = depthgen_augment::RgbImage::new(fs.width, fs.height, fs.rgb.clone()).unwrap();
            assert_eq!(
                p.apply(&src).unwrap().data,
                fc.rgb,
                "{op} frame {k} does not replay"
            );
            changed += usize::from(fc.rgb != fs.rgb);
            if op == "gray" {
                assert!(fc.rgb.chunks(3).all(|px| px[0] == px[1] && px[1] == px[2]));
            }
        }
        assert!(changed > 0, "{op} changed no frame");
    }
    // Resume: a removed copy is redone, the rest kept, and the result is the same.
    std::fs::remove_file(aug.join("seq-00005.mcap")).unwrap();
    assert!(
        run(&[
            "augment",
            src.to_str().unwrap(),
            "--out",
            aug.to_str().unwrap(),
            "--seed",
            "4",
            "--quiet"
        ])
        .status
        .success()
    );
    assert!(sequence_files(&aug) == sequence_files(&again));
}

pub(crate) const REDUCED_ENCODER: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/train/tests/fixtures/encoder_official.safetensors"
);

/// The largest absolute element difference of two tensors of one shape.
fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn features_cache_holds_the_encoder_output_of_every_frame() {
    use candle_core::{Device, Tensor};
    use depthgen_train::{Encoder, EncoderConfig};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let generate = [
        "gen",
        "--out",
        data.to_str().unwrap(),
        "--sequences",
        "2",
        "--frames",
        "5",
        "--height",
        "64",
        "--width",
        "96",
        "--quiet",
    ];
    assert!(run(&generate).status.success());
    let features = |extra: &[&str]| {
        let mut a = vec![
            "features",
            data.to_str().unwrap(),
            "--encoder-weights",
            REDUCED_ENCODER,
            "--heads",
            "2",
            "--input",
            "56x84",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    features(&["--dtype", "f32", "--batch", "2"]);
    let ids: Vec<_> = std::fs::read_dir(data.join("features"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(ids.len(), 1);
    let file = ids[0].join("seq-00001.safetensors");
    let cached = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
    let feats = &cached["features"];
    assert_eq!(feats.dims(), &[5, 32, 4, 6]);
    let mut reader = SequenceReader::open(&data.join("seq-00001.mcap")).unwrap();
    let times: Vec<i64> = cached["timestamps_ns"].to_vec1().unwrap();
    assert_eq!(
        times,
        reader
            .frame_times_ns()
            .iter()
            .map(|&t| t as i64)
            .collect::<Vec<_>>()
    );
    let encoder = Encoder::load(
        Path::new(REDUCED_ENCODER),
        EncoderConfig {
            heads: Some(2),
            ..EncoderConfig::default()
        },
        &Device::Cpu,
    )
    .unwrap();
    let frame = reader.frame(3).unwrap();
    let x = depthgen_train::preprocess::preprocess(&frame.rgb, (64, 96), (56, 84), &Device::Cpu)
        .unwrap();
    let expected = encoder.forward(&x).unwrap().pop().unwrap();
    let got: Tensor = feats.get(3).unwrap().unsqueeze(0).unwrap();
    let diff = max_abs_diff(&got, &expected);
    assert!(diff < 1e-5, "cached frame 3 differs by {diff}");
    // Rerun keeps; a damaged file is redone; another input size is another cache.
    let before = std::fs::read(&file).unwrap();
    std::fs::write(&file, &before[..before.len() / 2]).unwrap();
    features(&["--dtype", "f32", "--batch", "3"]);
    assert_eq!(
        std::fs::read(&file).unwrap(),
        before,
        "batch size must not change the cache"
    );
    features(&["--dtype", "f16", "--layers", "all"]);
    assert_eq!(std::fs::read_dir(data.join("features")).unwrap().count(), 2);
    // f16 products (the GPU default) are another cache, recorded in the file, near the f32 one.
    features(&["--dtype", "f32", "--compute", "f16"]);
    let f16_dir = std::fs::read_dir(data.join("features"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            *p != ids[0] && p.join("seq-00001.safetensors").exists() && {
                let head = std::fs::read(p.join("seq-00001.safetensors")).unwrap();
                String::from_utf8_lossy(&head[..head.len().min(4096)])
                    .contains("\"compute\":\"f16\"")
            }
        })
        .expect("a cache recorded with compute f16");
    let f16_feats =
        &candle_core::safetensors::load(f16_dir.join("seq-00001.safetensors"), &Device::Cpu)
            .unwrap()["features"];
    let diff = max_abs_diff(f16_feats, feats);
    assert!(
        diff > 0.0 && diff < 5e-3,
        "f16 products differ from f32 by {diff}"
    );
}

#[test]
fn encode_writes_four_layers_and_names_a_wrong_weights_file() {
    let dir = tempfile::tempdir().unwrap();
    let img = dir.path().join("in.png");
    let rgb: Vec<u8> = (0..70 * 98 * 3).map(|i| (i * 7 % 256) as u8).collect();
    write_png(&img, 98, 70, &rgb);
    let out = dir.path().join("f.safetensors");
    let o = run(&[
        "encode",
        img.to_str().unwrap(),
        "--encoder-weights",
        REDUCED_ENCODER,
        "--heads",
        "2",
        "--input",
        "70x98",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    for i in 0..4 {
        assert_eq!(t[&format!("layer{i}")].dims(), &[1, 32, 5, 7]);
    }
    let o = run(&[
        "encode",
        img.to_str().unwrap(),
        "--encoder-weights",
        img.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("in.png"));
    let o = run(&[
        "encode",
        img.to_str().unwrap(),
        "--encoder-weights",
        REDUCED_ENCODER,
        "--input",
        "70x100",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("multiples of 14"));
}

#[test]
fn train_eval_ablate_run_on_cached_features_and_the_scratch_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let d = data.to_str().unwrap();
    let generate = tiny(d, &["--sequences", "4", "--frames", "10"]);
    assert!(run(&generate).status.success());
    // No cache yet: the error says how to make one.
    let runs = dir.path().join("runs");
    let cached_run = runs.join("dw");
    let train = |extra: &[&str]| {
        let mut a = vec![
            "train",
            "--data",
            d,
            "--history",
            "2",
            "--batch",
            "4",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    let o = train(&["--out", cached_run.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("depthgen features"));
    let f = run(&[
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
    assert!(f.status.success(), "{}", String::from_utf8_lossy(&f.stderr));

    let o = train(&["--out", cached_run.to_str().unwrap(), "--epochs", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for file in [
        "config.json",
        "weights.safetensors",
        "checkpoint.safetensors",
        "metrics.jsonl",
        "curves.png",
    ] {
        assert!(cached_run.join(file).exists(), "{file}");
    }
    assert_eq!(
        std::fs::read_to_string(cached_run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        2
    );
    // A finished run is not overwritten; --resume with more epochs continues it.
    assert!(
        !train(&["--out", cached_run.to_str().unwrap(), "--epochs", "2"])
            .status
            .success()
    );
    let o = train(&[
        "--out",
        cached_run.to_str().unwrap(),
        "--epochs",
        "3",
        "--resume",
    ]);
    assert!(
        !o.status.success(),
        "a changed --epochs is a different config"
    );
    let o = train(&[
        "--out",
        cached_run.to_str().unwrap(),
        "--epochs",
        "2",
        "--resume",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let e = run(&[
        "eval",
        "--run",
        cached_run.to_str().unwrap(),
        "--data",
        d,
        "--split",
        "test",
        "--quiet",
    ]);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let metrics: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cached_run.join("eval-test.json")).unwrap()).unwrap();
    assert!(metrics["metrics"]["mae_m"].as_f64().unwrap() > 0.0);
    assert!(metrics["constant_mean_baseline"]["mae_m"].as_f64().unwrap() > 0.0);
    assert_eq!(metrics["metrics"]["bands"].as_array().unwrap().len(), 4);
    assert!(cached_run.join("panels-test.png").exists());
    assert!(cached_run.join("errors-test-seq00003.png").exists());

    let scratch_run = runs.join("scratch");
    let o = train(&[
        "--out",
        scratch_run.to_str().unwrap(),
        "--encoder",
        "scratch",
        "--scratch-features",
        "4x6",
        "--epochs",
        "1",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scratch_run.join("config.json")).unwrap()).unwrap();
    assert_eq!(rc["baseline"], true);
    let e = run(&[
        "eval",
        "--run",
        scratch_run.to_str().unwrap(),
        "--data",
        d,
        "--split",
        "val",
        "--quiet",
    ]);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let metrics: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scratch_run.join("eval-val.json")).unwrap()).unwrap();
    assert_eq!(metrics["model"], "scratch baseline");

    // The trained baseline flies as the closed loop's perception.
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let flights = dir.path().join("flights");
    let perception = format!("run:{}", scratch_run.display());
    let o = fly_one_world(&flights, &cfg, &perception, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(flights.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["modes"][0]["flights"], 1);
    let risk = &summary["modes"][0]["learned_grid_vs_oracle"];
    assert!(risk["corridor_cells"].as_u64().unwrap() > 0, "{risk}");
    assert_eq!(risk["missed_by_true_depth"].as_array().unwrap().len(), 4);
    assert!(flights.join("run-scratch/flight-00000.png").exists());
    // The same model read as a lower quantile of its bins: another grid, the setting recorded.
    let quantile = dir.path().join("flights-q");
    let o = fly_one_world(&quantile, &cfg, &perception, &["--grid-quantile", "0.2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_ne!(
        std::fs::read(flights.join("flights.json")).unwrap(),
        std::fs::read(quantile.join("flights.json")).unwrap()
    );
    let q_summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(quantile.join("summary.json")).unwrap()).unwrap();
    assert_eq!(q_summary["config"]["grid_quantile"], 0.2);
    // The same flight through a cfmpc process over UDP: the same record, byte for byte.
    let via_cfmpc = dir.path().join("flights-cfmpc");
    let o = fly_one_world(&via_cfmpc, &cfg, &perception, &["--controller", "cfmpc"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(flights.join("flights.json")).unwrap(),
        std::fs::read(via_cfmpc.join("flights.json")).unwrap()
    );

    export_and_verify_bundles(dir.path(), &cached_run, &scratch_run);

    let ab = runs.join("ablate");
    let o = run(&[
        "ablate",
        "--data",
        d,
        "--out",
        ab.to_str().unwrap(),
        "--vary",
        "history=1,2",
        "--vary",
        "bins=4,8",
        "--epochs",
        "1",
        "--batch",
        "4",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(ab.join("ablation.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    assert!(
        std::fs::read_to_string(ab.join("ablation.md"))
            .unwrap()
            .contains("| Model | History | Time stride | # bins |")
    );
    let bad = run(&[
        "ablate",
        "--data",
        d,
        "--out",
        ab.to_str().unwrap(),
        "--vary",
        "depth=1",
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown setting"));
    // The default build trains on the CPU only and says how to get the GPU path.
    let unused = runs.join("unused");
    let unused = unused.to_str().unwrap();
    if !cfg!(feature = "wgpu") {
        let gpu = run(&["train", "--data", d, "--out", unused, "--device", "gpu"]);
        let msg = String::from_utf8_lossy(&gpu.stderr);
        assert!(
            !gpu.status.success() && msg.contains("--features wgpu"),
            "{msg}"
        );
        assert!(!Path::new(unused).exists());
    }
    let tpu = run(&["train", "--data", d, "--out", unused, "--device", "tpu"]);
    assert!(String::from_utf8_lossy(&tpu.stderr).contains("possible values: cpu, gpu, cuda"));
}

/// The test venv's Python (scripts/bootstrap.sh installs onnxruntime there).
pub(crate) fn peer_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".deps/py/bin/python");
    assert!(
        p.exists(),
        "{} missing: run scripts/bootstrap.sh",
        p.display()
    );
    p
}

/// A PNG with any IHDR fields and raw (unfiltered-row) data, for perception.py's battery.
fn raw_png(ihdr: Option<(u32, u32)>, raw: &[u8]) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8], body: &[u8]) {
        out.extend((body.len() as u32).to_be_bytes());
        out.extend(kind);
        out.extend(body);
        out.extend(0u32.to_be_bytes()); // perception.py does not check CRCs
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    if let Some((w, h)) = ihdr {
        let mut head = Vec::new();
        head.extend(w.to_be_bytes());
        head.extend(h.to_be_bytes());
        head.extend([8, 2, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &head);
    }
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut z, raw).unwrap();
    chunk(&mut out, b"IDAT", &z.finish().unwrap());
    chunk(&mut out, b"IEND", &[]);
    out
}

/// perception.py (the bundle's, onnxruntime) on the hostile inputs of each class: a named
/// error (argparse's exit 2 or exit 1) for a bad flag, file or bundle; a counted skip for a bad
/// frame, the good frames still run; never a traceback, and the inflated size is bounded.
fn perception_py_names_every_bad_input(dir: &Path, bundle: &Path) {
    let script = bundle.join("perception.py");
    let perception = |args: &[&str]| {
        Command::new(peer_python())
            .arg(&script)
            .args(["--runtime", "onnxruntime", "--bundle"])
            .arg(bundle)
            .args(args)
            .output()
            .unwrap()
    };
    let frames = dir.join("py-frames");
    std::fs::create_dir_all(&frames).unwrap();
    let good = std::fs::read(bundle.join("test/frame.png")).unwrap();
    std::fs::write(frames.join("a.png"), &good).unwrap();
    let f = frames.to_str().unwrap();
    let poses = dir.join("py-poses.txt");
    std::fs::write(&poses, "a.png 1 2 3\n").unwrap();
    let garbage = dir.join("py-garbage");
    std::fs::create_dir_all(&garbage).unwrap();
    std::fs::write(garbage.join("manifest.json"), "{nope").unwrap();
    let named = |args: &[&str], want: &str| {
        let o = perception(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(want) && !err.contains("Traceback"),
            "{args:?}: {err}"
        );
    };
    let poses_arg = poses.to_str().unwrap();
    let cases: [(&[&str], &str); 14] = [
        (
            &["--frames", f, "--cfmpc", "127.0.0.1"],
            "--cfmpc '127.0.0.1': expected HOST:PORT",
        ),
        (
            &["--frames", f, "--cfmpc", "127.0.0.1:99999"],
            "port 1..65535",
        ),
        (
            &["--frames", f, "--cfmpc", "no-such-host.invalid:47800"],
            "cannot resolve",
        ),
        (
            &["--frames", f, "--static-pose", "1,2"],
            "--static-pose: expected 7",
        ),
        (
            &["--frames", f, "--static-pose", "0,0,0,nan,0,0,0"],
            "--static-pose",
        ),
        (
            &["--frames", f, "--static-pose", "0,0,0,0,0,0,0"],
            "norm 0.0000",
        ),
        (&["--frames", f, "--poses", poses_arg], "py-poses.txt:1"),
        (&["--frames", f, "--idle-exit", "nan"], "--idle-exit nan"),
        (&["--frames", f, "--idle-exit", "-1"], "--idle-exit -1"),
        (
            &["--frames", f, "--px4-odometry", "--px4-namespace", "a b"],
            "--px4-namespace 'a b'",
        ),
        (&["--ros-image", "/cam era"], "--ros-image '/cam era'"),
        (
            &["--frames", f, "--grid-topic", "/a b"],
            "--grid-topic '/a b'",
        ),
        (
            &["--frames", "/nonexistent/frames"],
            "--frames /nonexistent/frames",
        ),
        (
            &["--frames", f, "--runtime", "tensorrt"],
            "--runtime tensorrt needs TensorRT",
        ),
    ];
    for (args, want) in cases {
        named(args, want);
    }
    let o = Command::new(peer_python())
        .arg(&script)
        .args(["--runtime", "onnxruntime", "--frames", f, "--bundle"])
        .arg(&garbage)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("manifest.json: not JSON"),
        "{err}"
    );

    // Frames: each bad one skipped with its reason, the good ones (first and last) run.
    let bad = dir.join("py-bad-frames");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("00-good.png"), &good).unwrap();
    std::fs::write(bad.join("01-truncated.png"), &good[..good.len() / 2]).unwrap();
    std::fs::write(bad.join("02-no-ihdr.png"), raw_png(None, &[0; 64])).unwrap();
    std::fs::write(
        bad.join("03-huge.png"),
        raw_png(Some((50_000, 50_000)), &[0; 64]),
    )
    .unwrap();
    std::fs::write(bad.join("04-zero-wide.png"), raw_png(Some((0, 64)), &[])).unwrap();
    // 1x1 declared, 256 MiB inflated: refused at the declared 4 bytes.
    std::fs::write(
        bad.join("05-bomb.png"),
        raw_png(Some((1, 1)), &vec![0; 256 << 20]),
    )
    .unwrap();
    std::fs::write(
        bad.join("06-other-size.png"),
        raw_png(Some((50, 50)), &vec![0; 50 * 151]),
    )
    .unwrap();
    std::fs::write(bad.join("07-good.png"), &good).unwrap();
    let o = perception(&["--frames", bad.to_str().unwrap(), "--print"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("Traceback"), "{err}");
    let ran: Vec<String> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["frame"].to_string())
        .collect();
    assert_eq!(ran, ["\"00-good.png\"", "\"07-good.png\""], "{err}");
    for want in [
        "\"frame: truncated PNG\": 1",
        "\"frame: no PNG header\": 1",
        "\"frame: PNG size\": 2",
        "\"frame: PNG data\": 1",
        "\"frame: size\": 1",
        "inflates beyond its declared 4 bytes",
        "50x50 frame (the bundle's camera is",
    ] {
        assert!(err.contains(want), "{want}: {err}");
    }
}

/// Bundles of both runs verify; a changed byte, a path out of the bundle, a missing encoder and
/// an existing output are refused by name.
fn export_and_verify_bundles(dir: &Path, cached_run: &Path, scratch_run: &Path) {
    let bundle = dir.join("bundle");
    let o = run(&[
        "export",
        "--run",
        cached_run.to_str().unwrap(),
        "--encoder-weights",
        REDUCED_ENCODER,
        "--heads",
        "2",
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "manifest.json",
        "encoder.onnx",
        "decoder.onnx",
        "build_engines.sh",
        "check_engines.py",
        "cfmpc.json",
        "test/frame.png",
        "test/features.f32",
    ] {
        assert!(bundle.join(f).exists(), "{f}");
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bundle.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["encoder"]["opset"], 17);
    let ops: Vec<&str> = manifest["encoder"]["op_types"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(
        ops.contains(&"Erf") && !ops.contains(&"LayerNormalization"),
        "{ops:?}"
    );
    let script = std::fs::read_to_string(bundle.join("build_engines.sh")).unwrap();
    assert!(
        script.contains("--layerPrecisions=blocks.0.norm1.mean:fp32"),
        "{script}"
    );
    assert!(script.contains("--precisionConstraints=obey") && script.contains("--fp16"));
    // Nothing from the bundle runs unless asked.
    let v = run(&["bundle", "verify", bundle.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&v.stdout);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    assert!(out.contains("not run: pass --probe-cfmpc"), "{out}");
    let v = run(&[
        "bundle",
        "verify",
        bundle.to_str().unwrap(),
        "--probe-cfmpc",
    ]);
    let out = String::from_utf8_lossy(&v.stdout);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    assert!(out.contains("answered a probe"), "{out}");

    // `bundle run` on the test frame alone gives the recorded grid (the ring starts full of it).
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::copy(bundle.join("test/frame.png"), frames.join("a.png")).unwrap();
    let r = run(&[
        "bundle",
        "run",
        bundle.to_str().unwrap(),
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let line: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let expected = manifest["test"]["expected_grid"].as_array().unwrap();
    let got = line["grid"].as_array().unwrap();
    assert_eq!(got.len(), 28);
    for (g, e) in got.iter().zip(expected) {
        assert!((g.as_f64().unwrap() - e.as_f64().unwrap()).abs() < 1e-5);
    }
    // A frame of another size than the bundle's camera is refused, not resized.
    let other = dir.join("frames-other");
    std::fs::create_dir_all(&other).unwrap();
    let small = other.join("small.png");
    depthgen_datasets::import::testdata::write_rgb_image(&small, (50, 50), &[90u8; 50 * 50 * 3])
        .unwrap();
    let r = run(&[
        "bundle",
        "run",
        bundle.to_str().unwrap(),
        "--frames",
        other.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && err.contains("small.png") && err.contains("50x50"),
        "{err}"
    );

    // One changed byte in the decoder is named.
    let tampered = dir.join("tampered");
    std::fs::create_dir_all(tampered.join("test")).unwrap();
    for entry in walk(&bundle) {
        let rel = entry.strip_prefix(&bundle).unwrap();
        std::fs::copy(&entry, tampered.join(rel)).unwrap();
    }
    let mut bytes = std::fs::read(tampered.join("decoder.onnx")).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    std::fs::write(tampered.join("decoder.onnx"), &bytes).unwrap();
    let v = run(&["bundle", "verify", tampered.to_str().unwrap()]);
    let msg = String::from_utf8_lossy(&v.stderr);
    assert!(
        !v.status.success() && msg.contains("decoder.onnx") && msg.contains("sha256"),
        "{msg}"
    );
    // A manifest entry outside the bundle.
    std::fs::write(tampered.join("decoder.onnx"), {
        bytes[mid] ^= 1;
        &bytes
    })
    .unwrap();
    let text = std::fs::read_to_string(tampered.join("manifest.json"))
        .unwrap()
        .replace("\"test/frame.png\"", "\"../frame.png\"");
    std::fs::write(tampered.join("manifest.json"), text).unwrap();
    let v = run(&["bundle", "verify", tampered.to_str().unwrap()]);
    let msg = String::from_utf8_lossy(&v.stderr);
    assert!(!v.status.success() && msg.contains("../frame.png"), "{msg}");

    // The scratch baseline exports without encoder weights; the cached run needs them.
    let scratch_bundle = dir.join("bundle-scratch");
    let o = run(&[
        "export",
        "--run",
        scratch_run.to_str().unwrap(),
        "--out",
        scratch_bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!scratch_bundle.join("encoder.onnx").exists());
    let v = run(&["bundle", "verify", scratch_bundle.to_str().unwrap()]);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    perception_py_names_every_bad_input(dir, &scratch_bundle);
    hostile_bundles_are_refused(dir, &scratch_bundle);
    signed_bundles_verify_with_their_key_only(dir, scratch_run);
    let o = run(&[
        "export",
        "--run",
        cached_run.to_str().unwrap(),
        "--out",
        dir.join("no-encoder").to_str().unwrap(),
    ]);
    let msg = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && msg.contains("--encoder-weights"),
        "{msg}"
    );
    assert!(!dir.join("no-encoder").exists());
    let o = run(&[
        "export",
        "--run",
        scratch_run.to_str().unwrap(),
        "--out",
        scratch_bundle.to_str().unwrap(),
    ]);
    let msg = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && msg.contains("not empty"), "{msg}");
    // A bundle flies as perception (tract), like the run it was exported from.
    let cfg = dir.join("fly-bundle.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let flights = dir.join("flights-bundle");
    let perception = format!("run:{}", scratch_bundle.display());
    let o = fly_one_world(&flights, &cfg, &perception, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = std::fs::read_to_string(flights.join("flights.json")).unwrap();
    let f: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    assert_eq!(f["perception"], perception.as_str());
    let from_run = std::fs::read_to_string(dir.join("flights/flights.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(from_run.lines().next().unwrap()).unwrap();
    // A bundle whose decoder changed after export does not fly.
    let changed = dir.join("bundle-changed");
    for entry in walk(&scratch_bundle) {
        let target = changed.join(entry.strip_prefix(&scratch_bundle).unwrap());
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &target).unwrap();
    }
    let mut decoder = std::fs::read(changed.join("decoder.onnx")).unwrap();
    let last = decoder.len() - 1;
    decoder[last] ^= 1;
    std::fs::write(changed.join("decoder.onnx"), decoder).unwrap();
    let o = fly_one_world(
        &dir.join("flights-changed"),
        &cfg,
        &format!("run:{}", changed.display()),
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("decoder.onnx") && err.contains("file changed"),
        "{err}"
    );
    // A cached-encoder run flies too, as a bundle whose encoder takes normalised frames of any
    // camera (the bundle resizes them as the feature cache did).
    let cached_bundle = dir.join("bundle-normalized");
    let o = run(&[
        "export",
        "--run",
        cached_run.to_str().unwrap(),
        "--encoder-weights",
        REDUCED_ENCODER,
        "--heads",
        "2",
        "--encoder-input",
        "normalized",
        "--out",
        cached_bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cached_flights = dir.join("flights-cached");
    let o = fly_one_world(
        &cached_flights,
        &cfg,
        &format!("run:{}", cached_bundle.display()),
        &[],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(cached_flights.join("flights.json").exists());
    // tract and burn agree to float rounding, so the flights agree to far below a millimetre.
    for key in ["outcome", "time_s", "contact_geom", "grid_frames"] {
        assert_eq!(f[key], r[key], "{key}: bundle {f} run {r}");
    }
    for key in ["path_length_m", "max_c", "mean_speed_mps"] {
        let (a, b) = (f[key].as_f64().unwrap(), r[key].as_f64().unwrap());
        assert!(
            (a - b).abs() <= 1e-5 * b.abs().max(1.0),
            "{key}: {a} vs {b}"
        );
    }
}

#[test]
fn encoder_weights_resolve_a_model_id_through_the_hf_cache() {
    let dir = tempfile::tempdir().unwrap();
    let img = dir.path().join("f.png");
    let rgb: Vec<u8> = (0..56 * 84 * 3).map(|i| (i * 7 % 251) as u8).collect();
    write_png(&img, 84, 56, &rgb);
    // The layout huggingface_hub writes: refs/main names the snapshot holding the file.
    let repo = dir
        .path()
        .join("hf")
        .join("hub")
        .join("models--depth-anything--Depth-Anything-V2-Small");
    let snapshot = repo.join("snapshots").join("0123abcd");
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs").join("main"), "0123abcd").unwrap();
    std::fs::copy(
        REDUCED_ENCODER.replace(".safetensors", ".pth"),
        snapshot.join("depth_anything_v2_vits.pth"),
    )
    .unwrap();
    let encode = |weights: &str, out: &Path| {
        depthgen()
            .args([
                "encode",
                img.to_str().unwrap(),
                "--encoder-weights",
                weights,
                "--heads",
                "2",
            ])
            .args(["--input", "56x84", "--out", out.to_str().unwrap()])
            .env("HF_HOME", dir.path().join("hf"))
            .env("HF_HUB_OFFLINE", "1")
            .output()
            .unwrap()
    };
    let by_id = dir.path().join("id.safetensors");
    let o = encode("depth-anything/Depth-Anything-V2-Small", &by_id);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let by_path = dir.path().join("path.safetensors");
    assert!(encode(REDUCED_ENCODER, &by_path).status.success());
    let load = |p: &Path| {
        let t = candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
        t["layer3"].flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_eq!(load(&by_id), load(&by_path));
    // Not cached and offline: the error says how to get the file.
    let o = encode(
        "depth-anything/Depth-Anything-V2-Small-hf",
        &dir.path().join("x.safetensors"),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(
            "huggingface-cli download depth-anything/Depth-Anything-V2-Small-hf model.safetensors"
        ),
        "{err}"
    );
    let o = encode("no/such/thing", &dir.path().join("y.safetensors"));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no such file"));
}

/// A copy of `bundle` in `dir/name`, changed by `change`, through `bundle verify` (+ `extra`).
fn verify_changed(
    dir: &Path,
    bundle: &Path,
    name: &str,
    extra: &[&str],
    change: impl FnOnce(&Path),
) -> Output {
    let copy = dir.join(name);
    for entry in walk(bundle) {
        let target = copy.join(entry.strip_prefix(bundle).unwrap());
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &target).unwrap();
    }
    change(&copy);
    let mut args = vec!["bundle", "verify", copy.to_str().unwrap()];
    args.extend_from_slice(extra);
    run(&args)
}

/// Rewrites the manifest's size and hash of `file` to match what is on disk now: a tampered file
/// whose listing was edited with it.
fn relist(bundle: &Path, file: &str) {
    let path = bundle.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let on_disk = bundle.join(file);
    m["files"][file]["sha256"] = depthgen_datasets::fsio::sha256_file(&on_disk)
        .unwrap()
        .into();
    m["files"][file]["bytes"] = std::fs::metadata(&on_disk).unwrap().len().into();
    std::fs::write(&path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
}

/// A bundle is a closed set of plain files; its cfmpc runs only with --probe-cfmpc, and a
/// cfmpc that never answers is killed.
fn hostile_bundles_are_refused(dir: &Path, bundle: &Path) {
    let refused = |o: &Output, what: &str| {
        let msg = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && msg.contains(what),
            "expected {what:?}: {msg}"
        );
    };
    let o = verify_changed(dir, bundle, "extra", &[], |b| {
        std::fs::write(b.join("run-me.sh"), "echo hi").unwrap();
    });
    refused(&o, "run-me.sh");
    let o = verify_changed(dir, bundle, "link", &[], |b| {
        std::fs::remove_file(b.join("perception.py")).unwrap();
        std::os::unix::fs::symlink("/etc/hostname", b.join("perception.py")).unwrap();
    });
    refused(&o, "symbolic link");
    let o = verify_changed(dir, bundle, "fifo", &[], |b| {
        std::fs::remove_file(b.join("cfmpc.json")).unwrap();
        let made = std::process::Command::new("mkfifo")
            .arg(b.join("cfmpc.json"))
            .status();
        assert!(made.unwrap().success());
    });
    refused(&o, "special file");
    // The manifest's numbers are range-checked and its graph facts re-derived from the graphs.
    let edit_manifest = |b: &Path, edit: &dyn Fn(&mut serde_json::Value)| {
        let path = b.join("manifest.json");
        let mut m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        edit(&mut m);
        std::fs::write(&path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    };
    let o = verify_changed(dir, bundle, "fx", &[], |b| {
        edit_manifest(b, &|m| m["camera"]["fx"] = (-1.0).into());
    });
    refused(&o, "fx, fy > 0");
    let o = verify_changed(dir, bundle, "ops", &[], |b| {
        edit_manifest(b, &|m| {
            m["decoder"]["op_types"]
                .as_array_mut()
                .unwrap()
                .push("Abs".into());
        });
    });
    refused(&o, "operator types");
    let o = verify_changed(dir, bundle, "fma", &[], |b| {
        edit_manifest(b, &|m| m["decoder"]["fma"] = 7.into());
    });
    refused(&o, "multiply-accumulates");
    // The same on random edits: a listing edited never verifies, a flipped byte names its file.
    crate::hardening::fuzz::mutated_bundles_fail_or_keep_their_listing(dir, bundle, 24);
    // A cfmpc swapped for a script (its listing edited to match): not run by a plain verify;
    // with --probe-cfmpc it runs, prints nothing and is killed after the timeout.
    let binary = format!("cfmpc-{}-unknown-linux-gnu", std::env::consts::ARCH);
    let marker = dir.join("script-ran");
    let forked = dir.join("script-forked.pid");
    let script = format!(
        "#!/bin/sh\ntouch {}\nsleep 600 &\necho $! > {}\nexec sleep 600\n",
        marker.display(),
        forked.display()
    );
    let swap = |b: &Path| {
        std::fs::write(b.join(&binary), &script).unwrap();
        relist(b, &binary);
    };
    let o = verify_changed(dir, bundle, "script", &[], swap);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        !marker.exists(),
        "a plain verify ran a program from the bundle"
    );
    let started = std::time::Instant::now();
    let o = verify_changed(dir, bundle, "script-probed", &["--probe-cfmpc"], swap);
    refused(&o, "killed");
    assert!(
        started.elapsed().as_secs() < 60,
        "the probe was not cut off"
    );
    // What the script forked went with it (its process group was killed).
    let pid = std::fs::read_to_string(&forked).unwrap();
    let gone = || {
        std::fs::read_to_string(format!("/proc/{}/stat", pid.trim()))
            .map_or(true, |stat| stat.contains(") Z"))
    };
    let deadline = Instant::now() + Duration::from_secs(5);
    while !gone() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(gone(), "the probed script's child {pid} outlived it");
}

/// `bundle keygen`, `export --sign`, `bundle verify --key`: the right key passes, another key,
/// a manifest edited with its hashes, or no signature fails; the reference minisign (C, from
/// Debian) verifies the signature too.
fn signed_bundles_verify_with_their_key_only(dir: &Path, run_dir: &Path) {
    let keys = dir.join("keys");
    let o = run(&["bundle", "keygen", "--out", keys.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["bundle", "keygen", "--out", keys.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("never replaced"));
    use std::os::unix::fs::PermissionsExt as _;
    let mode = std::fs::metadata(keys.join("depthgen.key"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o600, "the secret key is the owner's only");
    let export_signed = |out: &Path, key: &Path| {
        run(&[
            "export",
            "--run",
            run_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--sign",
            key.to_str().unwrap(),
        ])
    };
    let signed = dir.join("bundle-signed");
    let o = export_signed(&signed, &keys.join("depthgen.key"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let public = keys.join("depthgen.pub");
    let verify = |bundle: &Path, key: &Path| {
        run(&[
            "bundle",
            "verify",
            bundle.to_str().unwrap(),
            "--key",
            key.to_str().unwrap(),
        ])
    };
    let o = verify(&signed, &public);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("signature: valid"));
    let reference = std::process::Command::new("minisign")
        .args(["-Vm", "manifest.json", "-p"])
        .arg(&public)
        .current_dir(&signed)
        .output()
        .expect("minisign (Debian package, installed by scripts/bootstrap.sh)");
    assert!(
        reference.status.success(),
        "{}",
        String::from_utf8_lossy(&reference.stderr)
    );
    // Another key.
    let other = dir.join("keys-other");
    assert!(
        run(&["bundle", "keygen", "--out", other.to_str().unwrap()])
            .status
            .success()
    );
    let o = verify(&signed, &other.join("depthgen.pub"));
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("does not verify"));
    // A file changed and its listing edited with it: the hashes agree, the signature does not.
    let o = verify_changed(
        dir,
        &signed,
        "signed-edited",
        &["--key", public.to_str().unwrap()],
        |b| {
            std::fs::write(b.join("perception.py"), "print('not the bundle')\n").unwrap();
            relist(b, "perception.py");
        },
    );
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("does not verify"));
    // An unsigned bundle when a key is asked for.
    let o = verify_changed(
        dir,
        &signed,
        "signed-stripped",
        &["--key", public.to_str().unwrap()],
        |b| {
            std::fs::remove_file(b.join("manifest.json.minisig")).unwrap();
        },
    );
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not signed"));
    // Bytes appended to the signature (a text line, 10 MB of zeros), or a signature that is a
    // link or a folder: refused by name, never verified from its first bytes.
    let sig = "manifest.json.minisig";
    type Change<'a> = &'a dyn Fn(&Path);
    let cases: [(&str, Change, &str); 4] = [
        (
            "sig-line",
            &|b| {
                let mut t = std::fs::read(b.join(sig)).unwrap();
                t.extend_from_slice(b"appended line\n");
                std::fs::write(b.join(sig), t).unwrap();
            },
            "expected 4, nothing appended",
        ),
        (
            "sig-zeros",
            &|b| {
                let mut t = std::fs::read(b.join(sig)).unwrap();
                t.resize(t.len() + (10 << 20), 0);
                std::fs::write(b.join(sig), t).unwrap();
            },
            "larger than 4096 bytes",
        ),
        (
            "sig-link",
            &|b| {
                std::fs::rename(b.join(sig), b.join("real.minisig")).unwrap();
                std::os::unix::fs::symlink(b.join("real.minisig"), b.join(sig)).unwrap();
            },
            "not a regular file",
        ),
        (
            "sig-folder",
            &|b| {
                std::fs::remove_file(b.join(sig)).unwrap();
                std::fs::create_dir(b.join(sig)).unwrap();
            },
            "not a regular file",
        ),
    ];
    for (name, change, want) in cases {
        let o = verify_changed(
            dir,
            &signed,
            name,
            &["--key", public.to_str().unwrap()],
            change,
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{name}: {err}");
    }
    // A secret key that is not one: refused before any bundle is written.
    let bad = dir.join("bundle-bad-key");
    let o = export_signed(&bad, &public);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--sign"));
    assert!(!bad.join("manifest.json").exists());
}

/// A short forest hall and a small camera: flights of a few simulated seconds.
pub(crate) const TINY_FLY: &str = r#"{"forest": {"length_m": 12.0, "width_m": 6.0, "clear_start_m": 3.0},
  "camera": {"width": 64, "height": 36, "fovy_deg": 60.0, "rate_hz": 15.0, "position_m": [0.12, 0.0, 0.0]},
  "latency_s": 0.0667, "extra_time_s": 4.0}"#;

/// `depthgen fly` over one world with the tiny config `cfg` and `perception`, plus `extra` flags.
fn fly_one_world(out: &Path, cfg: &Path, perception: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "fly",
        "--out",
        out.to_str().unwrap(),
        "--worlds",
        "1",
        "--config",
        cfg.to_str().unwrap(),
        "--perception",
        perception,
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// A 36 x 64 generated set of three sequences of `frames` frames in `dir/d`.
fn gen_tiny_forest(dir: &Path, frames: u32) -> PathBuf {
    let data = dir.join("d");
    let frames = frames.to_string();
    let args = [
        "gen",
        "--out",
        data.to_str().unwrap(),
        "--height",
        "36",
        "--width",
        "64",
        "--sequences",
        "3",
        "--frames",
        &frames,
        "--quiet",
    ];
    assert!(run(&args).status.success());
    data
}

/// `depthgen train` of a tiny scratch model (4 x 6 features, batch 4, one epoch) on `data` into
/// `out`, with `extra` flags.
fn train_tiny_scratch(data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut a = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--encoder",
        "scratch",
        "--scratch-features",
        "4x6",
        "--batch",
        "4",
        "--epochs",
        "1",
        "--quiet",
    ];
    a.extend_from_slice(extra);
    run(&a)
}

/// One world flown by `run:MODEL` into `out`: its line of flights.json.
fn fly_one_world_record(out: &Path, cfg: &Path, model: &Path) -> serde_json::Value {
    let o = fly_one_world(out, cfg, &format!("run:{}", model.display()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = std::fs::read_to_string(out.join("flights.json")).unwrap();
    serde_json::from_str::<serde_json::Value>(line.lines().next().unwrap()).unwrap()
}

fn fly_outputs(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for entry in walk(dir) {
        let name = entry.strip_prefix(dir).unwrap().display().to_string();
        if name != "timing.json" {
            files.push((name, std::fs::read(&entry).unwrap()));
        }
    }
    files.sort();
    files
}

pub(crate) fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Every file under `d` (but wall-clock `timing.json` and the job lock) with its bytes, by
/// relative path.
pub(crate) fn files_with_bytes(d: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<(PathBuf, Vec<u8>)> = walk(d)
        .into_iter()
        .filter(|p| {
            let lock = depthgen_datasets::fsio::LOCK_FILE;
            !p.ends_with("timing.json") && !p.ends_with(lock)
        })
        .map(|p| {
            (
                p.strip_prefix(d).unwrap().to_path_buf(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// `merged` holds the same files with the same bytes as `one` (a run in one piece against its
/// shards merged), wall-clock timings and locks aside.
pub(crate) fn assert_same_files(one: &Path, merged: &Path) {
    let (a, b) = (files_with_bytes(one), files_with_bytes(merged));
    assert_eq!(
        a.iter().map(|f| &f.0).collect::<Vec<_>>(),
        b.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{} differs from one run's", name.display());
    }
}

#[test]
fn fly_runs_every_mode_with_the_same_bytes_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let fly = |out: &Path, threads: &str| {
        let o = run(&[
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "2",
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            "oracle,depth,none",
            "--threads",
            threads,
            // Above the speed governor's 2 m/s floor: its slowed reference is thread-free too.
            "--speed",
            "4",
            "--quiet",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    fly(&a, "1");
    fly(&b, "2");
    let (fa, fb) = (fly_outputs(&a), fly_outputs(&b));
    assert_eq!(
        fa.iter().map(|f| &f.0).collect::<Vec<_>>(),
        fb.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{name} differs between --threads 1 and 2");
    }
    for mode in ["oracle", "depth", "none"] {
        for w in 0..2 {
            assert!(a.join(format!("{mode}/flight-{w:05}.png")).exists());
            assert!(a.join(format!("{mode}/flight-{w:05}.mcap")).exists());
        }
    }
    let flights = std::fs::read_to_string(a.join("flights.json")).unwrap();
    assert_eq!(flights.lines().count(), 6);
    for line in flights.lines() {
        let f: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(["success", "collision", "timeout"].contains(&f["outcome"].as_str().unwrap()));
        if f["perception"] == "none" {
            assert_eq!(f["max_c"], 0.0, "the baseline has no collision term");
        }
    }
    let md = std::fs::read_to_string(a.join("summary.md")).unwrap();
    assert!(md.contains("| oracle |") && md.contains("| none |"), "{md}");
    let timing: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("timing.json")).unwrap()).unwrap();
    assert!(timing["modes"][0]["solve_us_median"].as_f64().unwrap() > 0.0);
}

#[test]
fn fly_names_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("f");
    let o_str = out.to_str().unwrap();
    let bad_config = dir.path().join("bad.json");
    std::fs::write(&bad_config, r#"{"sped_mps": 2.0}"#).unwrap();
    let cases: [(&[&str], &str); 16] = [
        (&["--speed", "9"], "speed"),
        (&["--speed-governor", "-1"], "speed_governor.headway_s"),
        (&["--reference-slack", "-1"], "reference_lateral_slack_m"),
        (&["--sweep", "slack=0.25,11"], "reference_lateral_slack_m"),
        (&["--memory", "nan"], "memory_s"),
        (
            &["--reference-yaw", "north"],
            "expected world-x, mission or velocity",
        ),
        (&["--grid-quantile", "1.5"], "grid_quantile"),
        (&["--sweep", "quantile=0.2,0"], "grid_quantile"),
        (&["--reference-lead=-1"], "reference_lead_s"),
        (&["--sweep", "lead=0.5,nan"], "lead"),
        (&["--spacing", "0.5"], "spacing"),
        (
            &["--perception", "lidar"],
            "expected none, oracle, depth or run:DIR",
        ),
        (
            &["--perception", "run:/nonexistent/run"],
            "/nonexistent/run",
        ),
        (&["--config", bad_config.to_str().unwrap()], "sped_mps"),
        (&["--sweep", "qc=1,abc"], "abc"),
        (&["--sweep", "corridor=1e308"], "smoothing"),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["fly", "--out", o_str, "--worlds", "1", "--quiet"];
        args.extend_from_slice(extra);
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(err.contains(needle), "{extra:?}: {err}");
    }
}

#[test]
fn train_bench_measures_the_chosen_decoders_only() {
    let out = run(&["train", "--bench", "--bench-decoders", "depthwise"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    let v = &lines[0];
    assert_eq!(v["decoder"], "depthwise");
    assert_eq!(v["parameters"], 606_792);
    // samples/s x step time = the batch.
    let (rate, step_ms) = (
        v["train_samples_per_s"].as_f64().unwrap(),
        v["train_step_ms"].as_f64().unwrap(),
    );
    assert!((rate * step_ms / 1e3 - 16.0).abs() < 1e-6, "{v}");
    assert_eq!(v["anchor"], "benches/anchors/run.sh decoder depthwise");

    let out = run(&[
        "train",
        "--bench-decoders",
        "pool",
        "--data",
        "x",
        "--out",
        "y",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--bench"));
    let out = run(&["train", "--bench", "--bench-decoders", "wide"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("depthwise"));
}

/// The run (history 2, 0.2 s) in flight: at 15 Hz its grid after frames 0..=9 is the model's on
/// frames 6 and 9, at 60 Hz on frames 0 (the ring's fill) and 9; a 5 Hz camera (stride 1) fed
/// just those two frames gives the same grid, and another older frame gives another.
fn run_perception_reaches_back_the_spacing(run_dir: &Path) {
    use depthgen_train::perception::RunPerception;
    let frames: Vec<Vec<u8>> = (0..10u32)
        .map(|f| {
            (0..64 * 36 * 3u32)
                .map(|i| ((i.wrapping_mul(2_654_435_761) ^ f.wrapping_mul(40_503)) >> 13) as u8)
                .collect()
        })
        .collect();
    let grid_after = |hz: f64, order: &[usize]| {
        let mut p = RunPerception::load(run_dir, hz).unwrap();
        let mut grid = Vec::new();
        for &f in order {
            grid = p.grid(&frames[f], 64, 36).unwrap();
        }
        (p.stride(), grid)
    };
    let all: Vec<usize> = (0..10).collect();
    let (stride_15, at_15) = grid_after(15.0, &all);
    let (stride_60, at_60) = grid_after(60.0, &all);
    assert_eq!((stride_15, stride_60), (3, 12));
    let (stride_5, pair) = grid_after(5.0, &[6, 9]);
    assert_eq!((stride_5, &at_15), (1, &pair));
    assert_eq!(at_60, grid_after(5.0, &[0, 9]).1);
    assert_ne!(
        at_15,
        grid_after(5.0, &[8, 9]).1,
        "the older frame must matter"
    );
}

#[test]
fn a_history_spacing_in_seconds_sets_the_stride_at_every_cameras_rate() {
    let dir = tempfile::tempdir().unwrap();
    let data = gen_tiny_forest(dir.path(), 16);
    let run_dir = dir.path().join("run");
    let train = |extra: &[&str]| {
        train_tiny_scratch(&data, &run_dir, &[&["--history", "2"], extra].concat())
    };
    for bad in [
        &["--history-spacing", "0.2", "--stride", "2"][..],
        &["--history-spacing", "3"],
        &["--history-spacing", "0"],
    ] {
        let o = train(bad);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--history-spacing"),
            "{bad:?}: {err}"
        );
    }
    // 0.2 s is 12 frames of the generator's 60 Hz camera: windows end at frames 12..16.
    let o = train(&["--history-spacing", "0.2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["config"]["history_spacing_s"], 0.2, "{config}");
    run_perception_reaches_back_the_spacing(&run_dir);
    // The bundle's stride is the spacing at the drone camera's rate, and the rate is recorded.
    let export = |name: &str, hz: &str| {
        let bundle = dir.path().join(name);
        let o = run(&[
            "export",
            "--run",
            run_dir.to_str().unwrap(),
            "--camera-hz",
            hz,
            "--out",
            bundle.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(bundle.join("manifest.json")).unwrap()).unwrap();
        (bundle, m)
    };
    let (at_40, m) = export("b40", "40");
    assert_eq!(
        (m["stride"].as_u64(), m["camera_hz"].as_f64()),
        (Some(8), Some(40.0))
    );
    // The tiny flights' camera runs at 15 Hz: the 40 Hz bundle is refused by name, a 15 Hz one
    // (stride 3) flies as the run folder does at that rate.
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let o = fly_one_world(
        &dir.path().join("f40"),
        &cfg,
        &format!("run:{}", at_40.display()),
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("camera_hz 40") && err.contains("--camera-hz 15"),
        "{err}"
    );
    let (at_15, m) = export("b15", "15");
    assert_eq!(m["stride"].as_u64(), Some(3));
    // The Jetson's perception.py checks the recorded rate before it uses the bundle.
    let mut bad_rate = m.clone();
    bad_rate["camera_hz"] = serde_json::json!(-15.0);
    std::fs::write(at_40.join("manifest.json"), bad_rate.to_string()).unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::copy(at_15.join("test/frame.png"), frames.join("a.png")).unwrap();
    let o = Command::new(peer_python())
        .arg(at_15.join("perception.py"))
        .args(["--runtime", "onnxruntime", "--bundle"])
        .arg(&at_40)
        .arg("--frames")
        .arg(&frames)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("camera_hz") && !err.contains("Traceback"),
        "{err}"
    );
    let flight =
        |name: &str, model: &Path| fly_one_world_record(&dir.path().join(name), &cfg, model);
    let (from_bundle, from_run) = (flight("f15", &at_15), flight("frun", &run_dir));
    for key in ["outcome", "grid_frames", "contact_geom"] {
        assert_eq!(from_bundle[key], from_run[key], "{key}");
    }
    for key in ["path_length_m", "max_c", "mean_speed_mps"] {
        let (a, b) = (
            from_bundle[key].as_f64().unwrap(),
            from_run[key].as_f64().unwrap(),
        );
        assert!(
            (a - b).abs() <= 1e-5 * b.abs().max(1.0),
            "{key}: {a} vs {b}"
        );
    }
}

#[test]
fn a_fused_history_bundle_gives_the_recorded_grid_in_onnxruntime_and_in_flight() {
    let dir = tempfile::tempdir().unwrap();
    let data = gen_tiny_forest(dir.path(), 8);
    let run_dir = dir.path().join("run");
    let o = train_tiny_scratch(&data, &run_dir, &["--history", "3", "--fuse-history"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["shape"]["fused_history"], true, "{config}");
    let bundle = dir.path().join("b");
    let o = run(&[
        "export",
        "--run",
        run_dir.to_str().unwrap(),
        "--out",
        bundle.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bundle.join("manifest.json")).unwrap()).unwrap();
    // The Jetson's script, through onnxruntime, on the test frame alone (its ring starts full
    // of it) gives the grid tract recorded at export.
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::copy(bundle.join("test/frame.png"), frames.join("a.png")).unwrap();
    let o = Command::new(peer_python())
        .arg(bundle.join("perception.py"))
        .args(["--runtime", "onnxruntime", "--print", "--bundle"])
        .arg(&bundle)
        .arg("--frames")
        .arg(&frames)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (got, expected) = (
        line["grid"].as_array().unwrap(),
        manifest["test"]["expected_grid"].as_array().unwrap(),
    );
    assert_eq!(got.len(), 28);
    for (g, e) in got.iter().zip(expected) {
        let (g, e) = (g.as_f64().unwrap(), e.as_f64().unwrap());
        assert!((g - e).abs() < 1e-4, "onnxruntime {g} vs tract {e}");
    }
    // In flight the bundle (tract) and the run folder (burn) fly the same world alike.
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let flight =
        |name: &str, model: &Path| fly_one_world_record(&dir.path().join(name), &cfg, model);
    let (from_bundle, from_run) = (flight("fb", &bundle), flight("fr", &run_dir));
    for key in ["outcome", "grid_frames", "contact_geom"] {
        assert_eq!(from_bundle[key], from_run[key], "{key}");
    }
}

#[test]
fn recorded_flights_are_a_dataset_that_fine_tunes_a_model() {
    let dir = tempfile::tempdir().unwrap();
    // The generated set at the flights' camera (64 x 36, 60 degrees), so the two train together.
    let data = gen_tiny_forest(dir.path(), 8);
    let run0 = dir.path().join("run0");
    let train = |out: &Path, extra: &[&str]| {
        train_tiny_scratch(&data, out, &[&["--history", "2"], extra].concat())
    };
    let o = train(&run0, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // The model's own flights on tuning worlds, recorded; the same bytes whatever --threads.
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let perception = format!("run:{}", run0.display());
    let record = |name: &str, threads: &str, seed: &str| {
        let rec = dir.path().join(name);
        let o = run(&[
            "fly",
            "--out",
            dir.path().join(format!("f-{name}")).to_str().unwrap(),
            "--worlds",
            "2",
            "--seed",
            seed,
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            &format!("none,{perception}"),
            "--record",
            rec.to_str().unwrap(),
            "--threads",
            threads,
            "--no-mcap",
            "--quiet",
        ]);
        (rec, o)
    };
    let (rec, o) = record("rec", "2", "1000000");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (rec_b, o) = record("rec-b", "1", "1000000");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(sequence_files(&rec), sequence_files(&rec_b));
    assert_eq!(
        std::fs::read(rec.join("manifest.json")).unwrap(),
        std::fs::read(rec_b.join("manifest.json")).unwrap()
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rec.join("manifest.json")).unwrap()).unwrap();
    // `none` has no camera: two sequences, the model's flights, numbered 0 and 1.
    let sequences = manifest["sequences"].as_array().unwrap();
    assert_eq!(sequences.len(), 2, "{manifest}");
    assert_eq!(manifest["config"]["recorded_by"], "depthgen fly --record");
    assert_eq!(manifest["config"]["perception"][0], perception);
    assert_eq!(manifest["seed"], 1_000_000);
    // A recorded flight converts for ROS 2 like any dataset: every camera frame, its IMU, the
    // latched mount.
    let bags = dir.path().join("rec-bags");
    let o = run(&[
        "convert",
        rec.to_str().unwrap(),
        "--to",
        "rosbag2",
        "--out",
        bags.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut flight = SequenceReader::open(&rec.join("seq-00000.mcap")).unwrap();
    let frames: Vec<depthgen_datasets::Frame> = flight.frames().map(Result::unwrap).collect();
    let lines = read_bag(&bags.join("seq-00000"));
    check_bag_against_frames(&lines, &frames, &manifest["camera"], "16UC1");
    check_bag_imu_and_qos(&lines, &flight.imu().unwrap());
    let flights = std::fs::read_to_string(dir.path().join("f-rec/flights.json")).unwrap();
    let learned: Vec<serde_json::Value> = flights
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|f: &serde_json::Value| f["perception"] != "none")
        .collect();
    for (s, f) in sequences.iter().zip(&learned) {
        assert_eq!(s["world_seed"], f["world_seed"]);
        assert_eq!(s["ended_by_contact"], f["outcome"] == "collision");
    }
    // Evaluation worlds are never recorded.
    let (_, o) = record("rec-eval", "1", "0");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tuning worlds"));
    // A folder holding a file of someone else's, without a manifest: refused, left as it was.
    let foreign = dir.path().join("rec-foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("seq-00000.mcap"), b"my own recording").unwrap();
    let (_, o) = record("rec-foreign", "1", "1000000");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("holds seq-00000.mcap, which is not this recording's"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(foreign.join("seq-00000.mcap")).unwrap(),
        b"my own recording"
    );
    // A folder another job holds (gen, a second --record): refused at once.
    let locked = dir.path().join("rec-locked");
    std::fs::create_dir_all(&locked).unwrap();
    let held = depthgen_datasets::fsio::FolderLock::acquire(&locked).unwrap();
    let (_, o) = record("rec-locked", "1", "1000000");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("another depthgen job"),
        "{err}"
    );
    drop(held);
    // An interrupted recording (its own sequences, no manifest yet) resumes to the same set.
    let resumed = dir.path().join("rec-resumed");
    std::fs::create_dir_all(&resumed).unwrap();
    for (f, bytes) in sequence_files(&rec) {
        if f.starts_with("seq-") {
            std::fs::write(resumed.join(f), bytes).unwrap();
        }
    }
    let (_, o) = record("rec-resumed", "1", "1000000");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(rec.join("manifest.json")).unwrap(),
        std::fs::read(resumed.join("manifest.json")).unwrap()
    );

    // Read like a generated dataset.
    let o = run(&["stats", rec.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let insp = dir.path().join("inspect");
    let o = run(&[
        "inspect",
        rec.to_str().unwrap(),
        "--out",
        insp.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // A DAgger round: generated + recorded, from the model's weights.
    let run1 = dir.path().join("run1");
    let o = train(
        &run1,
        &[
            "--data",
            rec.to_str().unwrap(),
            "--init",
            run0.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run1.join("config.json")).unwrap()).unwrap();
    assert_eq!(rc["extra_data"][0]["config_hash"], manifest["config_hash"]);
    assert_eq!(rc["init"]["run"], run0.display().to_string());
    assert_ne!(
        std::fs::read(run0.join("weights.safetensors")).unwrap(),
        std::fs::read(run1.join("weights.safetensors")).unwrap()
    );
    // A model of another shape cannot be the start.
    let o = train(
        &dir.path().join("run2"),
        &["--bins", "4", "--init", run0.to_str().unwrap()],
    );
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--init"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A recipe of seconds: 3 short flights of data, one DAgger round over one world.
pub(crate) const TINY_RECIPE: &str = r#"
[data]
sequences = 3
duration_s = 0.25
width = 64
height = 36
family = "forest"

[train]
encoder = "scratch"
scratch_features = "4x6"
epochs = 1
max_train_samples = 12
batch = 4
loss = "l1"
lr = 3e-3

[rounds]
count = 1
worlds = 1
epochs = 1
spacing_m = 3.0
speed_mps = 2.0

[tuning]
worlds = 1
"#;

#[test]
fn a_recipe_killed_midway_resumes_to_the_same_model() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tiny.toml");
    std::fs::write(&file, TINY_RECIPE).unwrap();
    // Each recipe in its own folder, with the same relative --out: runs record their paths.
    let recipe = |cwd: &Path, extra: &[&str]| {
        std::fs::create_dir_all(cwd).unwrap();
        let mut a = vec![
            "recipe",
            file.to_str().unwrap(),
            "--out",
            "out",
            "--threads",
            "2",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = depthgen().current_dir(cwd).args(&a).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    // Stopped after gen, train r0, its tuning flights and round 1's recorded flights.
    recipe(&a, &["--stop-after", "4"]);
    let a = a.join("out");
    assert!(a.join("rounds/1/data/manifest.json").exists());
    assert!(!a.join("run").exists());
    recipe(a.parent().unwrap(), &[]);
    recipe(&b, &[]);
    let b = b.join("out");
    for file in [
        "run/weights.safetensors",
        "bundle/manifest.json",
        "bundle/decoder.onnx",
        "rounds/1/data/manifest.json",
    ] {
        assert!(
            std::fs::read(a.join(file)).unwrap() == std::fs::read(b.join(file)).unwrap(),
            "{file} differs between the resumed and the uninterrupted recipe"
        );
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("report.json")).unwrap()).unwrap();
    let rounds = report["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2, "{report}");
    assert_eq!(rounds[0]["seed"], 1_000_000);
    assert!(rounds[1]["perception"].as_str().unwrap().ends_with("/run"));
    assert!(report["eval_test"]["mae_m"].as_f64().unwrap() > 0.0);
    let run_cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("run/config.json")).unwrap()).unwrap();
    assert!(
        run_cfg["init"]["run"]
            .as_str()
            .unwrap()
            .ends_with("runs/r0")
    );
    assert!(
        std::fs::read_to_string(a.join("report.md"))
            .unwrap()
            .contains("| round |")
    );

    // A finished step whose output changed is run again, not trusted: the truncated final
    // weights come back as the uninterrupted recipe's.
    let weights = a.join("run/weights.safetensors");
    let full = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &full[..full.len() / 2]).unwrap();
    recipe(a.parent().unwrap(), &[]);
    assert!(
        std::fs::read(&weights).unwrap() == full,
        "the truncated weights were trusted"
    );
    // A folder that is not a recipe's, or one another job holds: refused, nothing written.
    let not_recipe = |out: &Path, want: &str| {
        let o = run(&[
            "recipe",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{err}");
        assert!(!out.join("fly.json").exists() && !out.join("data").exists());
    };
    let foreign = dir.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), b"mine").unwrap();
    not_recipe(&foreign, "holds notes.txt and is not a recipe's folder");
    let locked = dir.path().join("locked");
    std::fs::create_dir_all(&locked).unwrap();
    let _held = depthgen_datasets::fsio::FolderLock::acquire(&locked).unwrap();
    not_recipe(&locked, "another depthgen job");

    // Unknown keys and bad values name the key.
    std::fs::write(
        &file,
        TINY_RECIPE.replace("[tuning]", "[tuning]\nwrlds = 3"),
    )
    .unwrap();
    let o = run(&[
        "recipe",
        file.to_str().unwrap(),
        "--out",
        dir.path().join("c").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("wrlds"));
    std::fs::write(&file, TINY_RECIPE.replace("count = 1", "count = 1000")).unwrap();
    let o = run(&[
        "recipe",
        file.to_str().unwrap(),
        "--out",
        dir.path().join("c").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("rounds.count"));
    // Values checked by the steps' own commands, all before the first step: nothing written.
    let c = dir.path().join("c");
    for (recipe_text, extra, want) in [
        (
            TINY_RECIPE.replace("speed_mps = 2.0", "speed_mps = -1.0"),
            &[][..],
            "speed",
        ),
        (
            TINY_RECIPE.replace("spacing_m = 3.0", "spacing_m = 1.2"),
            &[][..],
            "spacing",
        ),
        (
            TINY_RECIPE.replace("batch = 4", "batch = 4000000000"),
            &[][..],
            "--batch: expected 1..=65536",
        ),
        (
            TINY_RECIPE.replace(
                "speed_mps = 2.0",
                "speed_mps = 2.0\n[rounds.dense]\nspacing_m = 2.0\nworlds = 1\nfrom_round = 5",
            ),
            &[][..],
            "rounds.dense.from_round",
        ),
        (
            TINY_RECIPE.to_string(),
            &["--encoder-weights", "w.safetensors"][..],
            "reads no encoder weights",
        ),
        (
            TINY_RECIPE.to_string(),
            &["--threads", "0"][..],
            "--threads 0",
        ),
    ] {
        std::fs::write(&file, &recipe_text).unwrap();
        let mut args = vec![
            "recipe",
            file.to_str().unwrap(),
            "--out",
            c.to_str().unwrap(),
            "--quiet",
        ];
        args.extend_from_slice(extra);
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{want}: {err}");
        assert!(!c.join("data").exists(), "{want}: a step ran");
    }
}

#[test]
fn the_depth_anything_recipe_runs_end_to_end_on_the_reduced_vit() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("dav2s.toml");
    let cached = TINY_RECIPE
        .replace(
            "encoder = \"scratch\"\nscratch_features = \"4x6\"\n",
            "encoder = \"cached\"\n",
        )
        .replace(
            "[rounds]",
            "[features]\ninput = \"28x42\"\nheads = 2\n\n[rounds]",
        );
    assert!(cached.contains("encoder = \"cached\"") && cached.contains("heads = 2"));
    std::fs::write(&file, &cached).unwrap();
    let out = dir.path().join("out");
    let recipe = |extra: &[&str]| {
        let mut a = vec![
            "recipe",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threads",
            "2",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    // The features need the weights.
    let o = recipe(&[]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--encoder-weights"));
    let o = recipe(&["--encoder-weights", REDUCED_ENCODER]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Every dataset got its cache, every round flew its model's bundle (tract runs the encoder).
    for d in ["data", "rounds/1/data"] {
        assert!(out.join(d).join("features").is_dir(), "{d}");
    }
    for b in ["rounds/1/bundle", "rounds/final/bundle", "bundle"] {
        assert!(out.join(b).join("encoder.onnx").exists(), "{b}");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["rounds"].as_array().unwrap().len(), 2);
    assert!(
        report["rounds"][1]["perception"]
            .as_str()
            .unwrap()
            .ends_with("final/bundle")
    );
}

/// Outcome, time, path length and clearance of every flight of a `fly` output.
fn flight_figures(dir: &Path) -> Vec<(String, f64, f64, f64)> {
    std::fs::read_to_string(dir.join("flights.json"))
        .unwrap()
        .lines()
        .map(|l| {
            let f: serde_json::Value = serde_json::from_str(l).unwrap();
            let num = |k: &str| f[k].as_f64().unwrap();
            (
                f["outcome"].as_str().unwrap().to_string(),
                num("time_s"),
                num("path_length_m"),
                num("min_clearance_m"),
            )
        })
        .collect()
}

/// `fly --controller px4`: the simulator plays PX4 over DDS (odometry out in NED, setpoints
/// applied through the motor model) to a `cfmpc --px4` process per flight. Float32 odometry on
/// the wire and the set-up exchange keep it from being bit-identical; outcomes are the same and
/// the flights agree within 0.2 s, 2% of the path and 5 cm of clearance.
#[test]
fn fly_through_px4_over_dds_agrees_with_the_in_process_controller() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let fly = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "2",
            "--config",
        ];
        args.extend([
            cfg.to_str().unwrap(),
            "--perception",
            "oracle",
            "--no-mcap",
            "--quiet",
        ]);
        args.extend_from_slice(extra);
        let o = run(&args);
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        flight_figures(&out)
    };
    let local = fly("local", &[]);
    for (name, command, release) in [
        ("tt", "thrust-torque", "1.16"),
        ("motors", "motors", "1.15"),
    ] {
        let px4 = fly(
            name,
            &[
                "--controller",
                "px4",
                "--px4-command",
                command,
                "--px4-release",
                release,
            ],
        );
        assert_eq!(px4.len(), local.len());
        for (a, b) in local.iter().zip(&px4) {
            assert_eq!(a.0, b.0, "{command}: outcome");
            assert!(
                (a.1 - b.1).abs() <= 0.2,
                "{command}: time {} vs {}",
                a.1,
                b.1
            );
            assert!(
                (a.2 - b.2).abs() <= 0.02 * a.2,
                "{command}: path {} vs {}",
                a.2,
                b.2
            );
            assert!(
                (a.3 - b.3).abs() <= 0.05,
                "{command}: clearance {} vs {}",
                a.3,
                b.3
            );
        }
    }
    // PX4 returns only the motor command: c is reported as not carried, never as 0.
    let summary = std::fs::read_to_string(dir.path().join("tt/summary.md")).unwrap();
    assert!(
        summary.contains("n/a (the PX4 link does not carry c)"),
        "{summary}"
    );
    let flights = std::fs::read_to_string(dir.path().join("tt/flights.json")).unwrap();
    let first: serde_json::Value = serde_json::from_str(flights.lines().next().unwrap()).unwrap();
    assert!(first["max_c"].is_null(), "{first}");
    let o = run(&[
        "fly",
        "--out",
        dir.path().join("r").to_str().unwrap(),
        "--controller",
        "px4",
        "--px4-command",
        "rates",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("rate controller"));
}

/// `fly --curve`: every mode at each spacing, each point a complete fly output, the curve files
/// from them; a rerun reuses the finished points; a mismatched point folder is named.
#[test]
fn fly_curve_flies_every_point_and_charts_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let out = dir.path().join("curve");
    let args = [
        "fly",
        "--out",
        out.to_str().unwrap(),
        "--worlds",
        "2",
        "--config",
        cfg.to_str().unwrap(),
        "--compare",
        "oracle,none",
        "--curve",
        "spacing=2.5,3",
        "--no-mcap",
        "--quiet",
    ];
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let curve: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("curve.json")).unwrap()).unwrap();
    assert_eq!(curve["curve"], "spacing");
    let points = curve["points"].as_array().unwrap();
    assert_eq!(points.len(), 2);
    for (p, v) in points.iter().zip([2.5, 3.0]) {
        assert_eq!(p["value"], v);
        let modes = p["modes"].as_array().unwrap();
        assert_eq!(modes.len(), 2);
        assert_eq!(modes[0]["perception"], "oracle");
        let n = |o: &str| modes[1][o]["count"].as_u64().unwrap();
        assert_eq!(n("success") + n("collision") + n("timeout"), 2);
        // Each point is the flight run a plain `fly --spacing v` makes.
        let summary: serde_json::Value = serde_json::from_slice(
            &std::fs::read(out.join(format!("spacing-{v}/summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["config"]["forest"]["spacing_m"], v);
        assert_eq!(&summary["modes"], &p["modes"]);
        // Each point's ceiling: its forest worlds searched once, whatever the modes.
        assert_eq!(p["passable"]["of"], 2);
        assert!(p["passable"]["passable"].as_u64().unwrap() <= 2);
        assert_eq!(&summary["passable"], &p["passable"]);
    }
    let png = std::fs::read(out.join("curve.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(
        std::fs::read_to_string(out.join("curve.md"))
            .unwrap()
            .contains("| 2.5 | oracle |")
    );
    assert!(
        std::fs::read_to_string(out.join("curve.md"))
            .unwrap()
            .contains("| 2.5 | passable (any controller's ceiling) |")
    );
    // A rerun reuses both points: same bytes.
    let before = std::fs::read(out.join("curve.json")).unwrap();
    let o = run(&args);
    assert!(o.status.success());
    assert_eq!(std::fs::read(out.join("curve.json")).unwrap(), before);
    // Other modes against those folders: refused, naming the folder.
    let mut other = args.to_vec();
    other[8] = "oracle";
    let o = run(&other);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("spacing-2.5"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = run(&[
        "fly",
        "--out",
        out.to_str().unwrap(),
        "--curve",
        "height=1,2",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected spacing or speed"));
}

/// `convert --to rosbag2`: an independent reader (PyPI rosbags) reads every message of every
/// bag; stamps, encodings, pixels, depth, intrinsics, poses, twists and labels are the dataset's.
#[test]
fn convert_writes_rosbag2_bags_that_rosbags_reads_message_by_message() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let o = run(&tiny(
        data.to_str().unwrap(),
        &["--sequences", "2", "--frames", "4"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let convert = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "convert",
            data.to_str().unwrap(),
            "--to",
            "rosbag2",
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    let (mm, metres) = (dir.path().join("bags"), dir.path().join("bags32"));
    for (out, extra) in [
        (&mm, &[][..]),
        (&metres, &["--depth-encoding", "32fc1"][..]),
    ] {
        let o = convert(out, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // The same dataset and options give the same bytes.
    let again = dir.path().join("bags-again");
    assert!(convert(&again, &[]).status.success());
    let bag0 = |root: &Path| std::fs::read(root.join("seq-00000/seq-00000_0.mcap")).unwrap();
    assert_eq!(bag0(&mm), bag0(&again));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("manifest.json")).unwrap()).unwrap();
    let camera = &manifest["camera"];
    for seq in ["seq-00000", "seq-00001"] {
        let mut reader =
            depthgen_datasets::SequenceReader::open(&data.join(format!("{seq}.mcap"))).unwrap();
        let frames: Vec<depthgen_datasets::Frame> = reader.frames().map(Result::unwrap).collect();
        let imu = reader.imu().unwrap();
        assert!(
            imu.len() > frames.len(),
            "the IMU runs faster than the camera"
        );
        for (root, encoding) in [(&mm, "16UC1"), (&metres, "32FC1")] {
            let lines = read_bag(&root.join(seq));
            check_bag_against_frames(&lines, &frames, camera, encoding);
            check_bag_imu_and_qos(&lines, &imu);
        }
    }
    // A folder that is not empty is refused, never written into.
    let o = convert(&mm, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("not empty"), "{err}");
}

/// The messages of a bag as `tests/scripts/read_rosbag.py` (rosbags) prints them.
fn read_bag(bag: &Path) -> Vec<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/read_rosbag.py");
    let o = Command::new(peer_python())
        .arg(script)
        .arg(bag)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The bag's `/imu/data_raw` is the dataset's IMU sample for sample (base_link, no orientation),
/// and `/tf_static` alone is latched (transient local), so `ros2 bag play` hands the mount to
/// nodes started after it.
fn check_bag_imu_and_qos(lines: &[serde_json::Value], imu: &[(u64, depthgen_datasets::Imu)]) {
    let bag_imu: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|l| l["topic"] == "/imu/data_raw")
        .collect();
    assert_eq!(bag_imu.len(), imu.len());
    for (m, (t, s)) in bag_imu.iter().zip(imu) {
        assert_eq!((&m["t"], &m["stamp"]), (&(*t).into(), &(*t).into()));
        assert_eq!(
            (
                m["frame_id"].as_str(),
                m["orientation_covariance0"].as_f64()
            ),
            (Some("base_link"), Some(-1.0))
        );
        for i in 0..3 {
            assert_eq!(m["accel"][i].as_f64(), Some(s.accel[i]));
            assert_eq!(m["gyro"][i].as_f64(), Some(s.gyro[i]));
        }
    }
    for l in lines {
        let want = if l["topic"] == "/tf_static" {
            serde_json::json!(["transient_local"])
        } else {
            serde_json::json!([])
        };
        assert_eq!(l["durability"], want, "{}", l["topic"]);
    }
}

/// `v` in the body frame of world_from_body `q` (w, x, y, z): R^T v.
fn to_body(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    std::array::from_fn(|i| (0..3).map(|k| r[k][i] * v[k]).sum())
}

fn check_bag_against_frames(
    lines: &[serde_json::Value],
    frames: &[depthgen_datasets::Frame],
    camera: &serde_json::Value,
    depth_encoding: &str,
) {
    let on = |topic: &str| -> Vec<&serde_json::Value> {
        lines.iter().filter(|l| l["topic"] == topic).collect()
    };
    let n = frames.len();
    for topic in [
        "/camera/camera/color/image_raw",
        "/camera/camera/aligned_depth_to_color/image_raw",
        "/camera/camera/color/camera_info",
        "/tf",
        "/odom",
        "/depthgen/labels",
    ] {
        assert_eq!(on(topic).len(), n, "{topic}");
    }
    let tf_static = on("/tf_static");
    assert_eq!(tf_static.len(), 1);
    assert_eq!(
        (&tf_static[0]["parent"], &tf_static[0]["child"]),
        (
            &serde_json::json!("base_link"),
            &serde_json::json!("camera_optical")
        )
    );
    let close = |a: &serde_json::Value, b: f64, tol: f64| (a.as_f64().unwrap() - b).abs() <= tol;
    for (k, f) in frames.iter().enumerate() {
        let color = on("/camera/camera/color/image_raw")[k];
        assert_eq!(color["stamp"], f.time_ns);
        assert_eq!(color["t"], f.time_ns);
        assert_eq!(
            (color["encoding"].as_str(), color["step"].as_u64()),
            (Some("rgb8"), Some(u64::from(f.width) * 3))
        );
        assert_eq!(color["sha256"], depthgen_datasets::fsio::sha256_hex(&f.rgb));
        let depth = on("/camera/camera/aligned_depth_to_color/image_raw")[k];
        assert_eq!(depth["encoding"], depth_encoding);
        let values = depth["depth"].as_array().unwrap();
        assert_eq!(values.len(), f.depth.len());
        for (v, &d) in values.iter().zip(&f.depth) {
            match depth_encoding {
                "16UC1" if d.is_finite() && d <= 65.535 => {
                    assert!(close(v, f64::from(d) * 1000.0, 0.5), "{v} mm for {d} m");
                }
                "16UC1" => assert_eq!(v, 0.0, "no depth is 0"),
                _ if d.is_finite() => assert_eq!(v.as_f64(), Some(f64::from(d))),
                _ => assert_eq!(v, "inf"),
            }
        }
        let info = on("/camera/camera/color/camera_info")[k];
        let k_matrix: Vec<f64> = info["k"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let fx = camera["fx"].as_f64().unwrap();
        let (fy, cx, cy) = (
            camera["fy"].as_f64().unwrap(),
            camera["cx"].as_f64().unwrap(),
            camera["cy"].as_f64().unwrap(),
        );
        assert_eq!(k_matrix, [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]);
        assert_eq!(info["model"], "plumb_bob");
        let odom = on("/odom")[k];
        let s = &f.state;
        for i in 0..3 {
            assert!(close(&odom["p"][i], s.p[i], 1e-12));
            assert!(close(&odom["v_body"][i], to_body(s.q, s.v)[i], 1e-9));
            assert!(close(&odom["w_body"][i], s.w[i], 1e-12));
        }
        for i in 0..4 {
            assert!(close(&odom["q_wxyz"][i], s.q[i], 1e-12));
            assert!(close(&on("/tf")[k]["rotation_wxyz"][i], s.q[i], 1e-12));
        }
        let labels: depthgen_datasets::Labels =
            serde_json::from_value(on("/depthgen/labels")[k]["labels"].clone()).unwrap();
        assert_eq!(labels, f.labels);
    }
}

/// `gen --shard auto`: the shard from a cluster engine's array variables, the same bytes as the
/// explicit `--shard I/N`; without an engine, refused naming the variables.
#[test]
fn gen_shard_auto_reads_the_cluster_engines_array_index() {
    const ENGINE_VARS: [&str; 8] = [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
        "SLURM_ARRAY_TASK_STEP",
        "JOB_COMPLETION_INDEX",
        "AWS_BATCH_JOB_ARRAY_INDEX",
        "BATCH_TASK_INDEX",
    ];
    let dir = tempfile::tempdir().unwrap();
    let gen_into = |name: &str, shard: &str, env: &[(&str, &str)]| {
        let out = dir.path().join(name);
        let mut cmd = depthgen();
        for v in ENGINE_VARS {
            cmd.env_remove(v);
        }
        let o = cmd
            .args(tiny(
                out.to_str().unwrap(),
                &["--sequences", "3", "--frames", "3", "--shard", shard],
            ))
            .envs(env.iter().copied())
            .output()
            .unwrap();
        (out, o)
    };
    let (auto, o) = gen_into(
        "auto",
        "auto",
        &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (fixed, o) = gen_into("fixed", "1/2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(sequence_files(&auto), sequence_files(&fixed));
    assert!(auto.join("manifest.shard-1-of-2.json").exists());
    let (_, o) = gen_into("none", "auto", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("SLURM_ARRAY_TASK_ID"),
        "{err}"
    );
}

/// `fly --shard I/N` on three tasks (one through `--shard auto` as a Slurm array task), then
/// `merge`: every output of one run, byte for byte, but the wall-clock `timing.json`; a missing
/// shard or a shard of another run is refused.
#[test]
fn fly_shards_merge_into_the_outputs_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let fly = |name: &str, extra: &[&str], env: &[(&str, &str)]| {
        let out = dir.path().join(name);
        let mut a = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "3",
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            "oracle,none",
            "--no-mcap",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = depthgen()
            .args(&a)
            .env_remove("SLURM_ARRAY_TASK_ID")
            .envs(env.iter().copied())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        out
    };
    let one = fly("one", &[], &[]);
    let s0 = fly("s0", &["--shard", "0/3"], &[]);
    let s1 = fly(
        "s1",
        &["--shard", "auto"],
        &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ],
    );
    let s2 = fly("s2", &["--shard", "2/3"], &[]);
    let merged = dir.path().join("merged");
    let paths = |dirs: &[&Path]| -> Vec<String> {
        dirs.iter()
            .map(|d| d.to_str().unwrap().to_string())
            .collect()
    };
    let merge = |inputs: &[&Path], out: &Path| {
        let mut a = vec!["merge".to_string()];
        a.extend(paths(inputs));
        a.extend(["--out".to_string(), out.to_str().unwrap().to_string()]);
        depthgen().args(&a).output().unwrap()
    };
    let o = merge(&[&s0, &s1, &s2], &merged);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_files(&one, &merged);
    // A shard missing, or one of another run: refused by name.
    let o = merge(&[&s0, &s2], &dir.path().join("partial"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("missing worlds [1]"),
        "{err}"
    );
    let other = fly("other", &["--shard", "1/3", "--seed", "5"], &[]);
    let o = merge(&[&s0, &other, &s2], &dir.path().join("mixed"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("a shard of another run"),
        "{err}"
    );
}

/// `import rosbag` of a converted dataset gives its frames back: the same pixels, poses and
/// velocities, depth exactly (32FC1) or to 0.5 mm (16UC1), and the labels `gen` computed, from
/// the recorded attitude and velocity through the same collision model.
#[test]
fn import_rosbag_of_a_converted_dataset_gives_back_its_labels() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let o = run(&tiny(
        data.to_str().unwrap(),
        &["--sequences", "2", "--frames", "200"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (encoding, depth_tol) in [("32fc1", 0.0f32), ("16uc1", 0.000_501)] {
        let bags = dir.path().join(format!("bags-{encoding}"));
        let o = run(&[
            "convert",
            data.to_str().unwrap(),
            "--to",
            "rosbag2",
            "--out",
            bags.to_str().unwrap(),
            "--depth-encoding",
            encoding,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for seq in ["seq-00000", "seq-00001"] {
            let back = dir.path().join(format!("back-{encoding}-{seq}"));
            let o = run(&[
                "import",
                "rosbag",
                bags.join(seq).to_str().unwrap(),
                "--out",
                back.to_str().unwrap(),
                "--quiet",
            ]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let mut original = SequenceReader::open(&data.join(format!("{seq}.mcap"))).unwrap();
            let mut imported = SequenceReader::open(&back.join("seq-00000.mcap")).unwrap();
            assert_eq!(imported.len(), original.len(), "{encoding} {seq}");
            let mut d_off = 0;
            let fastest = (0..original.len())
                .map(|k| original.frame(k).unwrap().labels.forward_speed_mps)
                .fold(0.0, f64::max);
            assert!(fastest > 0.3, "the flight should move: {fastest} m/s");
            for k in 0..original.len() {
                let (a, b) = (original.frame(k).unwrap(), imported.frame(k).unwrap());
                assert_eq!(a.rgb, b.rgb);
                assert_eq!(b.time_ns, a.time_ns - original.frame(0).unwrap().time_ns);
                for (x, y) in a.depth.iter().zip(&b.depth) {
                    assert!(
                        (x.is_infinite() && y.is_infinite()) || (x - y).abs() <= depth_tol,
                        "{encoding}: depth {x} came back as {y}"
                    );
                }
                for i in 0..3 {
                    assert!((a.state.p[i] - b.state.p[i]).abs() < 1e-12);
                    assert!((a.state.v[i] - b.state.v[i]).abs() < 1e-9);
                }
                let (la, lb) = (&a.labels, &b.labels);
                let close = |x: f64, y: f64, tol: f64| (x - y).abs() <= tol;
                assert!(close(la.pitch_rad, lb.pitch_rad, 1e-9));
                assert!(close(la.forward_speed_mps, lb.forward_speed_mps, 1e-9));
                // Exact depth gives the labels back exactly; millimetre depth moves the corridor
                // box (its size follows d), so d may step by a few mm at a box edge.
                let d_tol = if depth_tol == 0.0 { 1e-6 } else { 1e-2 };
                assert!(
                    close(la.d_m, lb.d_m, d_tol),
                    "{encoding} d {} vs {}",
                    la.d_m,
                    lb.d_m
                );
                if !close(la.d_m, lb.d_m, 1e-3) {
                    d_off += 1;
                }
                assert!(close(la.c, lb.c, 1e-2), "{encoding} c {} vs {}", la.c, lb.c);
                for (x, y) in la.grid_m.iter().zip(&lb.grid_m) {
                    assert!((x - y).abs() <= 1e-3, "{encoding} grid {x} vs {y}");
                }
            }
            assert!(
                d_off * 20 <= original.len(),
                "{encoding} {seq}: d off by more than 1 mm in {d_off} of {} frames",
                original.len()
            );
        }
    }
    // The same bag in sqlite3 storage, written by rosbags: the same dataset.
    let bags = dir.path().join("bags-32fc1");
    let sqlite = dir.path().join("bag-sqlite3");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/to_sqlite3.py");
    let o = Command::new(peer_python())
        .arg(script)
        .arg(bags.join("seq-00001"))
        .arg(&sqlite)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        walk(&sqlite)
            .iter()
            .any(|p| p.extension().is_some_and(|e| e == "db3"))
    );
    let from_sqlite = dir.path().join("back-sqlite3");
    let o = run(&[
        "import",
        "rosbag",
        sqlite.to_str().unwrap(),
        "--out",
        from_sqlite.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut a =
        SequenceReader::open(&dir.path().join("back-32fc1-seq-00001/seq-00000.mcap")).unwrap();
    let mut b = SequenceReader::open(&from_sqlite.join("seq-00000.mcap")).unwrap();
    assert_eq!(a.len(), b.len());
    for k in 0..a.len() {
        let (fa, fb) = (a.frame(k).unwrap(), b.frame(k).unwrap());
        assert_eq!((fa.rgb, fa.depth, fa.labels), (fb.rgb, fb.depth, fb.labels));
    }
    // A bag without the topics asked for, or a file that is not a bag: refused by name.
    let o = run(&[
        "import",
        "rosbag",
        bags.join("seq-00000").to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
        "--odometry",
        "/no/such/odom",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--odometry /no/such/odom: no such topic"),
        "{err}"
    );
    let o = run(&[
        "import",
        "rosbag",
        data.join("manifest.json").to_str().unwrap(),
        "--out",
        dir.path().join("y").to_str().unwrap(),
    ]);
    assert!(!o.status.success() && !String::from_utf8_lossy(&o.stderr).contains("panicked"));
    // A truncated bag file and a metadata.yaml naming a file outside the bag: named errors.
    let hostile = dir.path().join("hostile");
    std::fs::create_dir_all(&hostile).unwrap();
    let mcap = std::fs::read(bags.join("seq-00000/seq-00000_0.mcap")).unwrap();
    std::fs::write(hostile.join("cut.mcap"), &mcap[..mcap.len() / 2]).unwrap();
    let outside = dir.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(
        outside.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  relative_file_paths:\n  - ../hostile/cut.mcap\n  version: 9\n",
    )
    .unwrap();
    for (bag, want) in [
        (hostile.join("cut.mcap"), "cut.mcap"),
        (outside.clone(), "../hostile/cut.mcap"),
    ] {
        let o = run(&[
            "import",
            "rosbag",
            bag.to_str().unwrap(),
            "--out",
            dir.path().join("z").to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(want) && !err.contains("panicked"),
            "{err}"
        );
    }
    assert!(!dir.path().join("z").join("manifest.json").exists());
}

/// `fly --curve ... --shard I/N`: each shard flies every point on its worlds; `merge` of the
/// shards writes the points and the curve files one run writes, byte for byte (`timing.json`
/// aside).
#[test]
fn curve_shards_merge_into_the_curve_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let curve = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut a = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "3",
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            "oracle,none",
            "--curve",
            "speed=2,3",
            "--no-mcap",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let one = curve("one", &[]);
    let s0 = curve("s0", &["--shard", "0/2"]);
    let s1 = curve("s1", &["--shard", "1/2"]);
    let merged = dir.path().join("merged");
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_files(&one, &merged);
    // One shard alone is refused, naming what is missing.
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        "--out",
        dir.path().join("half").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("missing worlds [1]"),
        "{err}"
    );
}

/// `fly --curve ... --beside OLD/curve.json`: the modes of an earlier curve on the same worlds and
/// flight config are drawn beside this run's, the curve files one run of every mode writes, byte
/// for byte; an earlier curve of other worlds or another config is refused by name.
#[test]
fn a_curve_beside_an_earlier_one_is_the_curve_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let curve = |name: &str, modes: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut a = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "2",
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            modes,
            "--curve",
            "speed=2,3",
            "--no-mcap",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = run(&a);
        (out, o)
    };
    let ok = |(out, o): (PathBuf, Output)| {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let both = ok(curve("both", "none,oracle", &[]));
    let earlier = ok(curve("earlier", "oracle", &[])).join("curve.json");
    let beside = earlier.to_str().unwrap();
    let later = ok(curve("later", "none", &["--beside", beside]));
    for f in ["curve.json", "curve.md", "curve.png"] {
        let (a, b) = (
            std::fs::read(both.join(f)).unwrap(),
            std::fs::read(later.join(f)).unwrap(),
        );
        assert!(a == b, "{f} differs from one run's");
    }
    for (extra, expected) in [
        (&["--seed", "7"][..], "`seed` is 0, this run's is 7"),
        (&["--spacing", "2.5"][..], "another flight config"),
    ] {
        let (_, o) = curve("refused", "none", &[&["--beside", beside], extra].concat());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("curve.json") && err.contains(expected),
            "{extra:?}: {err}"
        );
        std::fs::remove_dir_all(dir.path().join("refused")).ok();
    }
    // A file that is not a curve: an error naming it, before anything flies; never a panic.
    let bad = dir.path().join("bad.json");
    for (text, expected) in [
        ("{\"curve\": ", "not a curve.json"),
        ("[1, 2]", "`curve` is null"),
    ] {
        std::fs::write(&bad, text).unwrap();
        let (out, o) = curve("refused", "none", &["--beside", bad.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.code() == Some(1) && err.contains("bad.json") && err.contains(expected),
            "{text}: {err}"
        );
        assert!(
            !out.join("speed-2").exists(),
            "{text}: flew before the check"
        );
    }
}

/// `fly --record DIR --shard I/N`: each shard records its flights (the sequences' global
/// numbers) under a shard manifest; `merge` of the record shards is the dataset one run records,
/// byte for byte, beside the merged flights.
#[test]
fn recorded_flight_shards_merge_into_one_runs_recording() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let fly = |name: &str, extra: &[&str]| {
        let (out, rec) = (
            dir.path().join(name),
            dir.path().join(format!("{name}-rec")),
        );
        let mut a = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
            "--worlds",
            "3",
            "--seed",
            "1000000",
            "--config",
            cfg.to_str().unwrap(),
            "--compare",
            "oracle,none",
            "--no-mcap",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        rec
    };
    let one = fly("one", &[]);
    let r0 = fly("s0", &["--shard", "0/2"]);
    let r1 = fly("s1", &["--shard", "1/2"]);
    assert!(r0.join("manifest.shard-0-of-2.json").exists() && !r0.join("manifest.json").exists());
    let merged = dir.path().join("merged-rec");
    let o = run(&[
        "merge",
        r0.to_str().unwrap(),
        r1.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_files(&one, &merged);
}

/// `fly --sweep ... --shard I/N`: each shard flies every value on its tuning worlds; `merge` of
/// the shards writes the `sweep.jsonl` one run writes and prints the same best value.
#[test]
fn sweep_shards_merge_into_the_sweep_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fly.json");
    std::fs::write(&cfg, TINY_FLY).unwrap();
    let sweep = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut a = vec![
            "fly",
            "--out",
            out.to_str().unwrap(),
            "--worlds",
            "3",
            "--config",
            cfg.to_str().unwrap(),
            "--perception",
            "oracle",
            "--sweep",
            "qc=1,1e4",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (out, String::from_utf8_lossy(&o.stdout).into_owned())
    };
    let (one, printed) = sweep("one", &[]);
    let (s0, _) = sweep("s0", &["--shard", "0/2"]);
    let (s1, _) = sweep("s1", &["--shard", "1/2"]);
    let merged = dir.path().join("merged");
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(one.join("sweep.jsonl")).unwrap(),
        std::fs::read(merged.join("sweep.jsonl")).unwrap()
    );
    let best = |text: &str| {
        text.lines()
            .find(|l| l.starts_with("{\"best\""))
            .map(str::to_string)
    };
    assert_eq!(best(&printed), best(&String::from_utf8_lossy(&o.stdout)));
    assert!(best(&printed).is_some());
    let o = run(&[
        "merge",
        s1.to_str().unwrap(),
        "--out",
        dir.path().join("half").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("missing worlds [0, 2]"),
        "{err}"
    );
}
