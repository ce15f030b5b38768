//! Inputs that used to panic: mis-shaped or non-finite checkpoints, out-of-range NMPC configs,
//! a closed stdout.

use std::process::Stdio;

use candle_core::{Device, Tensor};

use super::{assert_refused, dataset};
use crate::cli::{REDUCED_ENCODER, depthgen, run, write_png};

fn reduced_encoder_with(
    dir: &std::path::Path,
    name: &str,
    change: impl FnOnce(&mut std::collections::HashMap<String, Tensor>),
) -> std::path::PathBuf {
    let mut tensors = candle_core::safetensors::load(REDUCED_ENCODER, &Device::Cpu).unwrap();
    change(&mut tensors);
    let path = dir.join(name);
    candle_core::safetensors::save(&tensors, &path).unwrap();
    path
}

#[test]
fn checkpoints_are_checked_tensor_by_tensor_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let img = dir.path().join("in.png");
    write_png(&img, 98, 70, &vec![90; 70 * 98 * 3]);
    let encode = |weights: &std::path::Path| {
        run(&[
            "encode",
            img.to_str().unwrap(),
            "--encoder-weights",
            weights.to_str().unwrap(),
            "--heads",
            "2",
            "--input",
            "70x98",
            "--out",
            dir.path().join("f.safetensors").to_str().unwrap(),
        ])
    };
    // A declared shape that does not fit the architecture (32 wide): named with both shapes.
    let wrong = reduced_encoder_with(dir.path(), "wrong.safetensors", |t| {
        let name = "pretrained.blocks.4.attn.qkv.weight";
        t.insert(
            name.into(),
            Tensor::zeros((96, 16), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert_refused(
        &encode(&wrong),
        &[
            "wrong.safetensors",
            "pretrained.blocks.4.attn.qkv.weight",
            "[96, 32]",
            "[96, 16]",
        ],
    );
    // A NaN weight: refused by name instead of all-NaN features.
    let nan = reduced_encoder_with(dir.path(), "nan.safetensors", |t| {
        let name = "pretrained.blocks.7.mlp.fc2.bias";
        let mut v = t[name].to_vec1::<f32>().unwrap();
        v[3] = f32::NAN;
        t.insert(name.into(), Tensor::new(v, &Device::Cpu).unwrap());
    });
    assert_refused(
        &encode(&nan),
        &["pretrained.blocks.7.mlp.fc2.bias", "not finite"],
    );
    // A block missing one tensor is reported by that tensor, not as a shorter model.
    let missing = reduced_encoder_with(dir.path(), "missing.safetensors", |t| {
        t.remove("pretrained.blocks.5.norm2.weight");
    });
    let o = encode(&missing);
    assert_refused(&o, &["pretrained.blocks.5.norm2.weight"]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("blocks found"));
    assert!(!dir.path().join("f.safetensors").exists());
}

#[test]
fn a_bad_checkpoint_leaves_no_feature_cache_behind() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 1, 4);
    let wrong = reduced_encoder_with(dir.path(), "wrong.safetensors", |t| {
        t.insert(
            "pretrained.pos_embed".into(),
            Tensor::zeros((1, 7, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let o = run(&[
        "features",
        data.to_str().unwrap(),
        "--encoder-weights",
        wrong.to_str().unwrap(),
        "--heads",
        "2",
        "--input",
        "70x98",
        "--quiet",
    ]);
    assert_refused(&o, &["pretrained.pos_embed", "square"]);
    let leftovers = super::files_below(&data)
        .into_iter()
        .filter(|p| p.starts_with("features"))
        .count();
    assert_eq!(leftovers, 0);
    // Features that overflow f16 fail mid-sequence: the half-written file and its parts go.
    let huge = reduced_encoder_with(dir.path(), "huge.safetensors", |t| {
        let name = "pretrained.norm.weight";
        let scaled = (&t[name] * 1e6).unwrap();
        t.insert(name.into(), scaled);
    });
    let o = run(&[
        "features",
        data.to_str().unwrap(),
        "--encoder-weights",
        huge.to_str().unwrap(),
        "--heads",
        "2",
        "--input",
        "70x98",
        "--layers",
        "all",
        "--dtype",
        "f16",
        "--quiet",
    ]);
    assert_refused(&o, &["f16"]);
    let partial: Vec<_> = super::files_below(&data)
        .into_iter()
        .filter(|p| {
            p.starts_with("features")
                && p.file_name()
                    .is_some_and(|n| n != depthgen_datasets::fsio::LOCK_FILE)
        })
        .collect();
    assert!(partial.is_empty(), "left behind: {partial:?}");
}

#[test]
fn nmpc_configs_are_range_checked_before_any_buffer_is_sized() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/tests/fixtures/nmpc/step.json"
    );
    for (config, needle) in [
        (r#"{"horizon": 0}"#, "horizon = 0"),
        (r#"{"horizon": 18446744073709551615}"#, "horizon"),
        (r#"{"dt_s": -1}"#, "dt_s"),
        (r#"{"horizon": "20"}"#, "c.json"),
    ] {
        let path = dir.path().join("c.json");
        std::fs::write(&path, config).unwrap();
        let o = run(&[
            "nmpc",
            "sim",
            "--scenario",
            scenario,
            "--config",
            path.to_str().unwrap(),
            "--out",
            dir.path().join("o.csv").to_str().unwrap(),
        ]);
        assert_refused(&o, &[needle]);
    }
    assert!(!dir.path().join("o.csv").exists());
}

#[test]
fn a_closed_stdout_ends_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 2, 4);
    let scenario = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/tests/fixtures/nmpc/step.json"
    );
    let csv = dir.path().join("o.csv");
    let commands: [Vec<&str>; 2] = [
        vec!["stats", data.to_str().unwrap()],
        vec![
            "nmpc",
            "sim",
            "--scenario",
            scenario,
            "--out",
            csv.to_str().unwrap(),
        ],
    ];
    for args in commands {
        let mut child = depthgen()
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader goes away, as `| head -0` does
        let o = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            matches!(o.status.code(), Some(0 | 141)),
            "{args:?}: {:?} {stderr}",
            o.status
        );
        assert!(stderr.is_empty(), "{args:?}: {stderr}");
    }
}
