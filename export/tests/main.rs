//! The exported graphs against the implementations they come from, run in tract: the decoder
//! variants and the scratch baseline against burn (batch-norm statistics randomised so folding
//! is exercised), the encoder against candle on the reduced ViT fixture in both input modes; the
//! op set, opset and bindings; the pooling and resize matrices against hand-derived values.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device as BurnDevice, Tensor, TensorData};
use candle_core::Device;
use depthgen_export::decoder::{adaptive_pool_matrix, decoder_graph};
use depthgen_export::encoder::{EncoderInput, encoder_graph, resize_matrix};
use depthgen_export::graph::OPSET;
use depthgen_export::run::OnnxModel;
use depthgen_export::{TENSORRT_8_5_OPS, unsupported_ops};
use depthgen_train::model::{
    DecoderKind, DepthModel, EncoderKind, ModelShape, SCRATCH_CHANNELS, bins_tensor,
};
use depthgen_train::optim::{NamedTensor, load_named, named_tensors};
use depthgen_train::preprocess::preprocess;
use depthgen_train::trainer::{RunConfig, TrainConfig};
use depthgen_train::{Encoder, EncoderConfig, PosInterp, Version};
use prost::Message;
use rand::{Rng, SeedableRng};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../train/tests/fixtures")
        .join(name)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn bins(k: usize) -> Vec<f64> {
    (0..k)
        .map(|i| 0.01 * (10.0f64 / 0.01).powf(i as f64 / (k - 1) as f64))
        .collect()
}

fn run_config(shape: ModelShape) -> RunConfig {
    RunConfig {
        config: TrainConfig {
            encoder: shape.encoder,
            decoder: shape.decoder,
            history: shape.history,
            scratch_feature_hw: shape.feature_hw,
            ..TrainConfig::default()
        },
        shape,
        bins_m: bins(shape.bins),
        data_dir: "unused".into(),
        data_seed: 0,
        data_config_hash: String::new(),
        extra_data: Vec::new(),
        init: None,
        parameters: 0,
        versions: BTreeMap::new(),
        baseline: shape.encoder == EncoderKind::Scratch,
    }
}

/// A seeded model whose batch-norm layers hold non-trivial statistics and affine parameters.
fn trained_like(shape: &ModelShape, seed: u64) -> (DepthModel, BTreeMap<String, NamedTensor>) {
    let device = BurnDevice::flex();
    let model = DepthModel::seeded(&device, shape, seed);
    let mut tensors = named_tensors(&model);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for (name, t) in &mut tensors {
        let range = if name.ends_with("running_mean") {
            -0.5..0.5
        } else if name.ends_with("running_var") {
            0.3..2.0
        } else if name.ends_with("bn.gamma") {
            0.5..1.5
        } else if name.ends_with("bn.beta") {
            -0.3..0.3
        } else {
            continue;
        };
        for v in &mut t.values {
            *v = rng.random_range(range.clone());
        }
    }
    let model = load_named(model, &tensors).expect("same names").valid();
    (model, tensors)
}

fn random_input(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| rng.random_range(-2.0..2.0)).collect()
}

#[test]
fn decoder_graphs_match_burn_for_every_variant_and_the_scratch_baseline() {
    let device = BurnDevice::flex();
    let cases = [
        (
            DecoderKind::Depthwise,
            EncoderKind::Cached,
            3,
            24,
            (19, 34),
            false,
            SCRATCH_CHANNELS,
        ),
        (
            DecoderKind::Vanilla,
            EncoderKind::Cached,
            2,
            16,
            (11, 15),
            false,
            SCRATCH_CHANNELS,
        ),
        (
            DecoderKind::Pool,
            EncoderKind::Cached,
            2,
            16,
            (13, 21),
            false,
            SCRATCH_CHANNELS,
        ),
        (
            DecoderKind::Depthwise,
            EncoderKind::Scratch,
            2,
            SCRATCH_CHANNELS,
            (5, 9),
            false,
            SCRATCH_CHANNELS,
        ),
        // The history fused at the input: the graph takes the same ring of frames.
        (
            DecoderKind::Depthwise,
            EncoderKind::Scratch,
            3,
            SCRATCH_CHANNELS,
            (5, 9),
            true,
            SCRATCH_CHANNELS,
        ),
        // A wider scratch encoder (the capacity lever): every layer scales with its output.
        (
            DecoderKind::Depthwise,
            EncoderKind::Scratch,
            2,
            SCRATCH_CHANNELS,
            (5, 9),
            true,
            96,
        ),
    ];
    for (i, (decoder, encoder, history, channels, feature_hw, fused_history, scratch_channels)) in
        cases.into_iter().enumerate()
    {
        let shape = ModelShape {
            decoder,
            encoder,
            history,
            feature_channels: channels,
            feature_hw,
            bins: 8,
            grid: (4, 7),
            fused_history,
            scratch_channels,
        };
        let (model, tensors) = trained_like(&shape, 10 + i as u64);
        if encoder == EncoderKind::Scratch {
            let first = &tensors["scratch.0.layers.0.weight"].shape;
            let cin = if fused_history { 3 * history } else { 3 };
            assert_eq!(
                first,
                &[scratch_channels / 4, cin, 3, 3],
                "the first convolution sees {cin} channels"
            );
            let last = &tensors["scratch.0.layers.2.weight"].shape;
            assert_eq!(last[..2], [scratch_channels, scratch_channels / 2]);
        }
        let run = run_config(shape);
        let graph = decoder_graph(&run, &tensors).unwrap();
        let input_shape = graph.inputs[0].shape.clone();
        let (fh, fw) = feature_hw;
        let expected_input = match encoder {
            EncoderKind::Cached => vec![history, channels, fh, fw],
            EncoderKind::Scratch => vec![history, 3, fh * 8, fw * 8],
        };
        assert_eq!(input_shape, expected_input, "{decoder} {encoder:?}");
        let x = random_input(input_shape.iter().product(), 100 + i as u64);
        let onnx = OnnxModel::load(&graph.bytes, "decoder.onnx").unwrap();
        let outputs = onnx.run(&[(&input_shape, &x)]).unwrap();
        let names: Vec<&str> = graph.outputs.iter().map(|b| b.name.as_str()).collect();
        assert_eq!(names, ["probabilities", "grid"]);
        let (p_shape, p) = &outputs[0];
        let (g_shape, grid) = &outputs[1];
        assert_eq!(p_shape, &[1, 8, 4, 7]);
        assert_eq!(g_shape, &[1, 4, 7]);

        let burn_shape = [
            1,
            input_shape[0] * input_shape[1],
            input_shape[2],
            input_shape[3],
        ];
        let input = Tensor::<4>::from_data(TensorData::new(x.clone(), burn_shape), &device);
        let reference: Vec<f32> = model
            .forward(input.clone(), &bins_tensor(&run.bins_m, &device))
            .into_data()
            .try_to_vec()
            .unwrap();
        let diff = max_abs_diff(grid, &reference);
        assert!(
            diff < 1e-4,
            "{decoder} {encoder:?}: grid differs by {diff} m"
        );
        let logits = model.logits(input);
        let reference_p: Vec<f32> = burn::tensor::activation::softmax(logits, 1)
            .into_data()
            .try_to_vec()
            .unwrap();
        let diff_p = max_abs_diff(p, &reference_p);
        assert!(
            diff_p < 1e-5,
            "{decoder} {encoder:?}: probabilities differ by {diff_p}"
        );
        // Not a constant output: the grid moves with the input.
        let spread = grid.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v))
            - grid.iter().fold(f32::INFINITY, |m, &v| m.min(v));
        assert!(spread > 1e-3, "{decoder}: the grid is flat ({spread})");
        assert!(unsupported_ops(&graph.op_types).is_empty());
        assert!(graph.op_types.contains("Clip"), "ReLU6 as Clip");
        assert!(
            !graph.op_types.contains("BatchNormalization"),
            "batch norm folded"
        );
    }
}

#[test]
fn an_input_of_another_shape_is_refused_naming_the_graph_and_the_binding() {
    let shape = ModelShape {
        decoder: DecoderKind::Depthwise,
        encoder: EncoderKind::Scratch,
        history: 2,
        feature_channels: SCRATCH_CHANNELS,
        feature_hw: (5, 9),
        bins: 8,
        grid: (4, 7),
        fused_history: false,
        scratch_channels: SCRATCH_CHANNELS,
    };
    let (_, tensors) = trained_like(&shape, 3);
    let graph = decoder_graph(&run_config(shape), &tensors).unwrap();
    let onnx = OnnxModel::load(&graph.bytes, "decoder.onnx").unwrap();
    let binding = graph.inputs[0].name.clone();
    // A camera of another size (what a bundle for another camera meets): 48 x 80 for 40 x 72.
    let other = [2, 3, 48, 80];
    let x = random_input(other.iter().product(), 1);
    let e = onnx.run(&[(&other, &x)]).unwrap_err().to_string();
    for needle in [
        "decoder.onnx",
        binding.as_str(),
        "[2, 3, 48, 80]",
        "[2, 3, 40, 72]",
    ] {
        assert!(e.contains(needle), "{needle} missing from: {e}");
    }
    assert!(!e.contains("Clashing"), "{e}");
    // A wrong count of inputs names the graph's bindings too.
    let e = onnx.run(&[]).unwrap_err().to_string();
    assert!(e.contains("decoder.onnx") && e.contains(&binding), "{e}");
    // The declared shape still runs.
    let fine = [2, 3, 40, 72];
    let x = random_input(fine.iter().product(), 2);
    assert_eq!(onnx.run(&[(&fine, &x)]).unwrap().len(), 2);
}

fn reduced_encoder() -> Encoder {
    let cfg = EncoderConfig {
        version: Version::V2,
        pos_interp: PosInterp::Official,
        heads: Some(2),
    };
    Encoder::load(&fixture("encoder_official.safetensors"), cfg, &Device::Cpu).unwrap()
}

#[test]
fn encoder_graph_matches_candle_in_both_input_modes() {
    let encoder = reduced_encoder();
    let weights = encoder.export_weights().unwrap();
    let (ih, iw) = (56, 84);
    let position = encoder.position_embedding_values(ih / 14, iw / 14).unwrap();
    // A camera frame larger than the encoder input, non-uniform scale.
    let (ch, cw) = (72, 100);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let rgb: Vec<u8> = (0..ch * cw * 3).map(|_| rng.random()).collect();
    let pre = preprocess(&rgb, (ch, cw), (ih, iw), &Device::Cpu).unwrap();
    let reference: Vec<f32> = encoder.forward(&pre).unwrap()[3]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(scale > 0.1, "features are not all zero");

    let normalized =
        encoder_graph(&weights, &position, (ih, iw), EncoderInput::Normalized).unwrap();
    let x: Vec<f32> = pre.flatten_all().unwrap().to_vec1().unwrap();
    let out = OnnxModel::load(&normalized.bytes, "encoder.onnx")
        .unwrap()
        .run(&[(&[1, 3, ih, iw], &x)])
        .unwrap();
    assert_eq!(out[0].0, [1, weights.dim, ih / 14, iw / 14]);
    let diff = max_abs_diff(&out[0].1, &reference);
    assert!(diff < 1e-4, "normalized input: features differ by {diff}");

    let camera = encoder_graph(
        &weights,
        &position,
        (ih, iw),
        EncoderInput::Camera {
            height: ch,
            width: cw,
        },
    )
    .unwrap();
    let pixels: Vec<f32> = rgb.iter().map(|&v| f32::from(v)).collect();
    let out = OnnxModel::load(&camera.bytes, "encoder.onnx")
        .unwrap()
        .run(&[(&[1, ch, cw, 3], &pixels)])
        .unwrap();
    let diff = max_abs_diff(&out[0].1, &reference);
    assert!(diff < 1e-4, "camera input: features differ by {diff}");

    for g in [&normalized, &camera] {
        assert!(unsupported_ops(&g.op_types).is_empty(), "{:?}", g.op_types);
        assert!(g.op_types.contains("Erf"), "GELU through Erf");
        assert!(!g.op_types.contains("LayerNormalization"));
        assert!(
            !g.op_types.contains("Resize"),
            "no Resize: positions baked, image resized by MatMul"
        );
        // Every block's two LayerNorms and the final one, 9 nodes each, all pinned to FP32.
        assert_eq!(g.fp32_layers.len(), (weights.blocks.len() * 2 + 1) * 9);
        let model = tract_onnx::pb::ModelProto::decode(&g.bytes[..]).unwrap();
        assert_eq!(model.opset_import.len(), 1);
        assert_eq!(model.opset_import[0].version, OPSET);
        let graph = model.graph.unwrap();
        let names: std::collections::HashSet<&str> =
            graph.node.iter().map(|n| n.name.as_str()).collect();
        assert_eq!(names.len(), graph.node.len(), "node names are unique");
        for layer in &g.fp32_layers {
            assert!(names.contains(layer.as_str()), "{layer} is a node");
        }
    }
}

#[test]
fn non_finite_or_misshapen_weights_are_refused_by_name() {
    let encoder = reduced_encoder();
    let mut weights = encoder.export_weights().unwrap();
    let position = encoder.position_embedding_values(4, 6).unwrap();
    weights.blocks[3].fc1_b[0] = f32::NAN;
    let e = encoder_graph(&weights, &position, (56, 84), EncoderInput::Normalized).unwrap_err();
    assert!(e.to_string().contains("blocks.3.mlp.fc1.bias"), "{e}");
    let mut weights = encoder.export_weights().unwrap();
    weights.blocks[1].proj_w.pop();
    let e = encoder_graph(&weights, &position, (56, 84), EncoderInput::Normalized).unwrap_err();
    assert!(e.to_string().contains("blocks.1.attn.proj.weight"), "{e}");
    let e = encoder_graph(
        &encoder.export_weights().unwrap(),
        &position,
        (56, 80),
        EncoderInput::Normalized,
    )
    .unwrap_err();
    assert!(e.to_string().contains("multiple"), "{e}");

    let shape = ModelShape {
        decoder: DecoderKind::Depthwise,
        encoder: EncoderKind::Cached,
        history: 2,
        feature_channels: 8,
        feature_hw: (5, 9),
        bins: 8,
        grid: (4, 7),
        fused_history: false,
        scratch_channels: SCRATCH_CHANNELS,
    };
    let (_, mut tensors) = trained_like(&shape, 3);
    tensors
        .get_mut("decoder.blocks.1.depthwise.bn.running_var")
        .unwrap()
        .values[2] = -1.0;
    let e = decoder_graph(&run_config(shape), &tensors).unwrap_err();
    assert!(
        e.to_string()
            .contains("decoder.blocks.1.depthwise.bn.running_var"),
        "{e}"
    );
    let (_, mut tensors) = trained_like(&shape, 3);
    tensors.get_mut("decoder.head.weight").unwrap().shape = vec![8, 161];
    let e = decoder_graph(&run_config(shape), &tensors).unwrap_err();
    assert!(e.to_string().contains("decoder.head.weight"), "{e}");
}

#[test]
fn pooling_and_resize_matrices_match_hand_derived_values() {
    // 5 x 9 -> 4 x 7: rows 0..2, 1..3, 2..4, 3..5; columns 0..2, 1..3, 2..4, 3..6, ...
    let m = adaptive_pool_matrix((5, 9), (4, 7));
    let cell = |y: usize, x: usize, r: usize, c: usize| m[(y * 9 + x) * 28 + r * 7 + c];
    assert_eq!(cell(0, 0, 0, 0), 0.25);
    assert_eq!(cell(1, 1, 0, 0), 0.25);
    assert_eq!(cell(2, 0, 0, 0), 0.0);
    // Column 3: floor(3 * 9 / 7) = 3 .. ceil(4 * 9 / 7) = 6, three columns, two rows.
    assert!((cell(1, 5, 1, 3) - 1.0 / 6.0).abs() < 1e-7);
    for r in 0..4 {
        for c in 0..7 {
            let total: f32 = (0..45).map(|i| m[i * 28 + r * 7 + c]).sum();
            assert!((total - 1.0).abs() < 1e-6, "cell ({r}, {c}) averages");
        }
    }
    // Same size: the identity. Halving: bicubic taps (-0.09375, 0.59375, 0.59375, -0.09375)
    // around each pair, borders clamped.
    let id = resize_matrix(4, 4);
    for o in 0..4 {
        for i in 0..4 {
            assert_eq!(id[o * 4 + i], if o == i { 1.0 } else { 0.0 });
        }
    }
    let half = resize_matrix(8, 4);
    let expected = [-0.09375, 0.59375, 0.59375, -0.09375];
    for (i, e) in expected.iter().enumerate() {
        assert!((half[8 + 1 + i] - e).abs() < 1e-6, "row 1 tap {i}");
    }
    for o in 0..4 {
        let total: f32 = half[o * 8..(o + 1) * 8].iter().sum();
        assert!((total - 1.0).abs() < 1e-6, "row {o} keeps constants");
    }
}

#[test]
fn the_tensorrt_op_list_excludes_what_8_5_lacks() {
    for op in [
        "LayerNormalization",
        "Gelu",
        "GroupNormalization",
        "Mod",
        "NonZero",
    ] {
        assert!(!TENSORRT_8_5_OPS.contains(&op), "{op}");
    }
    let ops = ["Conv".to_string(), "LayerNormalization".to_string()];
    assert_eq!(unsupported_ops(&ops), ["LayerNormalization"]);
}
