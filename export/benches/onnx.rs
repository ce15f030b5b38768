//! tract CPU time of the exported graphs at the deployment sizes: the ViT-S/14 encoder at
//! 266 x 476 (random weights with the real shapes) from the normalised input and from the
//! 544 x 960 camera frame, and the depthwise decoder on a ring of 4 feature maps. Prints one
//! JSON line per graph with its parameters and multiply-accumulates.

use burn::tensor::Device as BurnDevice;
use criterion::{Criterion, criterion_group, criterion_main};
use depthgen_export::decoder::decoder_graph;
use depthgen_export::encoder::{EncoderInput, encoder_graph};
use depthgen_export::graph::ExportedGraph;
use depthgen_export::run::{OnnxModel, fma_count};
use depthgen_train::model::{DecoderKind, DepthModel, EncoderKind, ModelShape, SCRATCH_CHANNELS};
use depthgen_train::optim::named_tensors;
use depthgen_train::trainer::{RunConfig, TrainConfig};
use depthgen_train::{EncoderWeights, FusedBlock};
use rand::{Rng, SeedableRng};

fn random(rng: &mut rand_chacha::ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// ViT-S/14: width 384, 6 heads, 12 blocks, MLP 1536.
fn vits(rng: &mut rand_chacha::ChaCha8Rng) -> EncoderWeights {
    let (d, hidden) = (384, 1536);
    let blocks = (0..12)
        .map(|_| FusedBlock {
            norm1: (vec![1.0; d], vec![0.0; d]),
            qkv_w: random(rng, d * 3 * d, 0.05),
            qkv_b: random(rng, 3 * d, 0.05),
            proj_w: random(rng, d * d, 0.05),
            proj_b: random(rng, d, 0.05),
            ls1: vec![0.1; d],
            norm2: (vec![1.0; d], vec![0.0; d]),
            fc1_w: random(rng, d * hidden, 0.05),
            fc1_b: random(rng, hidden, 0.05),
            fc2_w: random(rng, hidden * d, 0.05),
            fc2_b: random(rng, d, 0.05),
            ls2: vec![0.1; d],
        })
        .collect();
    EncoderWeights {
        dim: d,
        heads: 6,
        patch: 14,
        patch_weight: random(rng, d * 3 * 14 * 14, 0.05),
        patch_bias: random(rng, d, 0.05),
        cls_with_position: random(rng, d, 0.05),
        feature_block: 11,
        blocks,
        norm: (vec![1.0; d], vec![0.0; d]),
        ln_eps: 1e-6,
    }
}

fn report(name: &str, g: &ExportedGraph) {
    let fma = fma_count(&g.bytes, name).unwrap_or(0);
    println!(
        "{{\"graph\":\"{name}\",\"parameters\":{},\"gfma\":{:.3},\"bytes\":{}}}",
        g.parameters,
        fma as f64 / 1e9,
        g.bytes.len()
    );
}

fn bench(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let weights = vits(&mut rng);
    let (h, w) = (19, 34);
    let position = random(&mut rng, h * w * 384, 0.05);
    let mut group = c.benchmark_group("tract");
    group.sample_size(10);
    for (name, input, shape) in [
        (
            "encoder_vits_266x476_normalized",
            EncoderInput::Normalized,
            vec![1, 3, 266, 476],
        ),
        (
            "encoder_vits_266x476_from_camera_544x960",
            EncoderInput::Camera {
                height: 544,
                width: 960,
            },
            vec![1, 544, 960, 3],
        ),
    ] {
        let g = encoder_graph(&weights, &position, (266, 476), input).expect("graph");
        report(name, &g);
        let model = OnnxModel::load(&g.bytes, name).expect("tract loads it");
        let x = random(&mut rng, shape.iter().product(), 1.0);
        group.bench_function(name, |b| {
            b.iter(|| model.run(&[(&shape, &x)]).expect("runs"));
        });
    }
    let shape = ModelShape {
        decoder: DecoderKind::Depthwise,
        encoder: EncoderKind::Cached,
        history: 4,
        feature_channels: 384,
        feature_hw: (h, w),
        bins: 8,
        grid: (4, 7),
        fused_history: false,
        scratch_channels: SCRATCH_CHANNELS,
    };
    let model = DepthModel::seeded(&BurnDevice::flex(), &shape, 0);
    let run = RunConfig {
        config: TrainConfig::default(),
        shape,
        bins_m: (0..8)
            .map(|i| 0.01 * (1000.0f64).powf(f64::from(i) / 7.0))
            .collect(),
        data_dir: String::new(),
        data_seed: 0,
        data_config_hash: String::new(),
        extra_data: Vec::new(),
        init: None,
        parameters: 0,
        versions: Default::default(),
        baseline: false,
    };
    let g = decoder_graph(&run, &named_tensors(&model)).expect("graph");
    report("decoder_depthwise_h4", &g);
    let onnx = OnnxModel::load(&g.bytes, "decoder").expect("tract loads it");
    let dims = vec![4, 384, h, w];
    let x = random(&mut rng, dims.iter().product(), 1.0);
    group.bench_function("decoder_depthwise_h4_384x19x34", |b| {
        b.iter(|| onnx.run(&[(&dims, &x)]).expect("runs"));
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
