//! Conformance of the candle ViT with transformers' Dinov2Model on a reduced random model
//! (tests/fixtures/make_encoder_fixtures.py): both weight layouts, both position-interpolation
//! modes, both versions' layer choices, square and non-square inputs, batch 1 and 2.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use depthgen_train::{Compute, Encoder, EncoderConfig, Ops, PosInterp, Version};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The input both sides compute exactly: a hash of the flat index mapped to [-2, 2).
fn test_input(b: usize, h: usize, w: usize) -> Tensor {
    let data: Vec<f32> = (0..(b * 3 * h * w) as u64)
        .map(|i| {
            ((i.wrapping_mul(2_654_435_761) % (1 << 32)) as f64 / 4_294_967_296.0 * 4.0 - 2.0)
                as f32
        })
        .collect();
    Tensor::from_vec(data, (b, 3, h, w), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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
fn features_match_transformers_in_every_mode_and_layout() {
    let expected =
        candle_core::safetensors::load(fixture("encoder_features.safetensors"), &Device::Cpu)
            .unwrap();
    let mut worst: f32 = 0.0;
    let mut compared = 0;
    // Both implementations: the fused CPU kernels (the CPU default) and candle's ops (the CUDA path).
    for (weights, ops) in [
        ("encoder_official.safetensors", Ops::FusedCpu),
        ("encoder_hf.safetensors", Ops::FusedCpu),
        ("encoder_official.safetensors", Ops::Candle(Compute::F32)),
        ("encoder_hf.safetensors", Ops::Candle(Compute::F32)),
    ] {
        for (mode, interp) in [
            ("official", PosInterp::Official),
            ("transformers", PosInterp::Transformers),
        ] {
            for version in [Version::V1, Version::V2] {
                let cfg = EncoderConfig {
                    version,
                    pos_interp: interp,
                    heads: Some(2),
                };
                let encoder =
                    Encoder::load_with_ops(&fixture(weights), cfg, &Device::Cpu, ops).unwrap();
                for (b, h, w) in [(1, 266, 476), (2, 126, 126), (2, 70, 154)] {
                    let layers = encoder.forward(&test_input(b, h, w)).unwrap();
                    assert_eq!(layers.len(), 4);
                    for (layer, block) in layers.iter().zip(version.blocks()) {
                        let reference = &expected[&format!("{mode}_{b}x{h}x{w}_block{block}")];
                        assert_eq!(layer.dims(), reference.dims());
                        let diff = max_abs_diff(layer, reference);
                        assert!(
                            diff < 1e-4,
                            "{weights} {ops:?} {mode} {version:?} {b}x{h}x{w} block {block}: max error {diff}"
                        );
                        worst = worst.max(diff);
                        compared += 1;
                    }
                }
            }
        }
    }
    assert_eq!(compared, 4 * 2 * 2 * 3 * 4);
    eprintln!("encoder conformance: {compared} feature maps, max abs error {worst:.2e}");
}

fn mean_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn f16_products_stay_near_the_f32_reference() {
    // The GPU path's arithmetic (candle, products in f16, residual stream f32), run on the CPU.
    let expected =
        candle_core::safetensors::load(fixture("encoder_features.safetensors"), &Device::Cpu)
            .unwrap();
    let cfg = EncoderConfig {
        heads: Some(2),
        ..EncoderConfig::default()
    };
    let ops = Ops::Candle(Compute::F16);
    let encoder = Encoder::load_with_ops(
        &fixture("encoder_official.safetensors"),
        cfg,
        &Device::Cpu,
        ops,
    )
    .unwrap();
    let (mut worst, mut worst_mean) = (0.0f32, 0.0f32);
    for (b, h, w) in [(1, 266, 476), (2, 70, 154)] {
        let layers = encoder.forward(&test_input(b, h, w)).unwrap();
        for (layer, block) in layers.iter().zip(Version::V2.blocks()) {
            assert_eq!(layer.dtype(), candle_core::DType::F32);
            let reference = &expected[&format!("official_{b}x{h}x{w}_block{block}")];
            worst = worst.max(max_abs_diff(layer, reference));
            worst_mean = worst_mean.max(mean_abs_diff(layer, reference));
        }
    }
    eprintln!("f16 products: max abs error {worst:.2e}, mean abs error {worst_mean:.2e}");
    // Features are LayerNorm outputs of unit scale; f16 keeps 11 bits.
    assert!(worst < 2e-3 && worst_mean < 2e-4, "{worst} {worst_mean}");
    // And the products really ran in f16: not the f32 result.
    assert!(worst > 3e-5, "{worst}");
}

#[test]
fn modes_differ_off_the_training_grid() {
    // Official and transformers interpolation disagree on non-518 inputs: the switch matters.
    let expected =
        candle_core::safetensors::load(fixture("encoder_features.safetensors"), &Device::Cpu)
            .unwrap();
    let a = &expected["official_1x266x476_block11"];
    let b = &expected["transformers_1x266x476_block11"];
    let diff = max_abs_diff(a, b);
    assert!(diff > 1e-3, "{diff}");
}

#[test]
fn wrong_file_lists_missing_and_unexpected_tensors() {
    let dir = std::env::temp_dir().join(format!("depthgen-enc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut tensors =
        candle_core::safetensors::load(fixture("encoder_official.safetensors"), &Device::Cpu)
            .unwrap();
    tensors.remove("pretrained.blocks.3.attn.qkv.weight");
    tensors.insert(
        "pretrained.blocks.3.attn.qkv_typo.weight".into(),
        Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let path = dir.join("broken.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let e = Encoder::load(&path, EncoderConfig::default(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("broken.safetensors"), "{e}");
    assert!(
        e.contains("pretrained.blocks.3.attn.qkv.weight") && e.contains("qkv_typo"),
        "{e}"
    );
    let other = dir.join("other.safetensors");
    candle_core::safetensors::save(
        &std::collections::HashMap::from([(
            "decoder.w".to_string(),
            Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap(),
        )]),
        &other,
    )
    .unwrap();
    let e = Encoder::load(&other, EncoderConfig::default(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no Depth-Anything encoder tensors"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Full ViT-S dimensions (384 wide, 6 heads) at 266x476 and 518x518. The fixtures are too big to
/// commit: `python3 train/tests/fixtures/make_encoder_fixtures.py --full DIR`, then
/// `DEPTHGEN_FULL_ENCODER_FIXTURES=DIR cargo test -p depthgen-train --release -- --ignored`.
#[test]
#[ignore = "needs DEPTHGEN_FULL_ENCODER_FIXTURES (made by the fixture script with --full)"]
fn full_size_features_match_transformers() {
    let dir = PathBuf::from(
        std::env::var("DEPTHGEN_FULL_ENCODER_FIXTURES")
            .expect("set DEPTHGEN_FULL_ENCODER_FIXTURES"),
    );
    let expected =
        candle_core::safetensors::load(dir.join("encoder_features.safetensors"), &Device::Cpu)
            .unwrap();
    for weights in ["encoder_official.safetensors", "encoder_hf.safetensors"] {
        for ((mode, interp), ops) in [
            (("official", PosInterp::Official), Ops::FusedCpu),
            (("transformers", PosInterp::Transformers), Ops::FusedCpu),
            (("official", PosInterp::Official), Ops::Candle(Compute::F32)),
            (("official", PosInterp::Official), Ops::Candle(Compute::F16)),
        ] {
            let cfg = EncoderConfig {
                version: Version::V2,
                pos_interp: interp,
                heads: None,
            };
            let encoder =
                Encoder::load_with_ops(&dir.join(weights), cfg, &Device::Cpu, ops).unwrap();
            for (h, w) in [(266, 476), (518, 518)] {
                let layers = encoder.forward(&test_input(1, h, w)).unwrap();
                for (layer, block) in layers.iter().zip(Version::V2.blocks()) {
                    let reference = &expected[&format!("{mode}_1x{h}x{w}_block{block}")];
                    let diff = max_abs_diff(layer, reference);
                    eprintln!(
                        "full {weights} {ops:?} {mode} {h}x{w} block {block}: max abs error {diff:.3e}"
                    );
                    let bound = if ops == Ops::Candle(Compute::F16) {
                        1e-2
                    } else {
                        1e-3
                    };
                    assert!(diff < bound, "{diff}");
                }
            }
        }
    }
}

#[test]
fn pytorch_checkpoint_loads_like_safetensors() {
    let cfg = EncoderConfig {
        heads: Some(2),
        ..EncoderConfig::default()
    };
    let from_pth = Encoder::load(&fixture("encoder_official.pth"), cfg, &Device::Cpu).unwrap();
    let from_st =
        Encoder::load(&fixture("encoder_official.safetensors"), cfg, &Device::Cpu).unwrap();
    let x = test_input(1, 70, 154);
    let (a, b) = (from_pth.forward(&x).unwrap(), from_st.forward(&x).unwrap());
    for (u, v) in a.iter().zip(&b) {
        let diff = max_abs_diff(u, v);
        assert_eq!(diff, 0.0);
    }
}
