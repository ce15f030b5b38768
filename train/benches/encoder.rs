//! Encoder images/s at 266x476 and 518x518, batch 1 and 4, with random weights of the real
//! ViT-S/14 shapes (official names): `cargo bench -p depthgen-train --bench encoder`.
//! The CPU runs the fused f32 kernels (and, for the ratio, candle's op-by-op path once). With `--features cuda` and DEPTHGEN_BENCH_DEVICE=cuda it
//! runs on the GPU with f16 products (DEPTHGEN_BENCH_COMPUTE=f32 for f32) at batch 64 and 256.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_train::{Compute, Encoder, EncoderConfig, Ops};

/// A ViT-S/14 checkpoint with random weights in the official layout.
fn random_vits(path: &std::path::Path) {
    let dev = Device::Cpu;
    let (c, hidden) = (384usize, 1536usize);
    let r = |shape: &[usize], s: f64| Tensor::randn(0f32, s as f32, shape, &dev).unwrap();
    let mut t: HashMap<String, Tensor> = HashMap::new();
    t.insert("pretrained.cls_token".into(), r(&[1, 1, c], 0.02));
    t.insert("pretrained.pos_embed".into(), r(&[1, 1 + 37 * 37, c], 0.02));
    t.insert(
        "pretrained.patch_embed.proj.weight".into(),
        r(&[c, 3, 14, 14], 0.02),
    );
    t.insert("pretrained.patch_embed.proj.bias".into(), r(&[c], 0.02));
    for i in 0..12 {
        let p = format!("pretrained.blocks.{i}.");
        for (n, shape) in [
            ("norm1.weight", vec![c]),
            ("norm1.bias", vec![c]),
            ("attn.qkv.weight", vec![3 * c, c]),
            ("attn.qkv.bias", vec![3 * c]),
            ("attn.proj.weight", vec![c, c]),
            ("attn.proj.bias", vec![c]),
            ("ls1.gamma", vec![c]),
            ("norm2.weight", vec![c]),
            ("norm2.bias", vec![c]),
            ("mlp.fc1.weight", vec![hidden, c]),
            ("mlp.fc1.bias", vec![hidden]),
            ("mlp.fc2.weight", vec![c, hidden]),
            ("mlp.fc2.bias", vec![c]),
            ("ls2.gamma", vec![c]),
        ] {
            t.insert(format!("{p}{n}"), r(&shape, 0.02));
        }
    }
    t.insert(
        "pretrained.norm.weight".into(),
        Tensor::ones(c, DType::F32, &dev).unwrap(),
    );
    t.insert(
        "pretrained.norm.bias".into(),
        Tensor::zeros(c, DType::F32, &dev).unwrap(),
    );
    candle_core::safetensors::save(&t, path).unwrap();
}

fn bench(c: &mut Criterion) {
    let device = match std::env::var("DEPTHGEN_BENCH_DEVICE").as_deref() {
        Ok("cuda") => Device::new_cuda(0).expect("CUDA device"),
        _ => Device::Cpu,
    };
    let path = std::env::temp_dir().join("depthgen-vits-random.safetensors");
    random_vits(&path);
    let compute = match (std::env::var("DEPTHGEN_BENCH_COMPUTE").as_deref(), &device) {
        (Ok("f32"), _) | (Err(_), Device::Cpu) => Compute::F32,
        _ => Compute::F16,
    };
    let ops = Ops::for_device(&device, compute);
    let encoder = Encoder::load_with_ops(&path, EncoderConfig::default(), &device, ops).unwrap();
    let batches: &[usize] = if device.is_cpu() { &[1, 4] } else { &[64, 256] };
    let mut group = c.benchmark_group("encoder_vits14");
    group.sample_size(10);
    for (h, w) in [(266usize, 476usize), (518, 518)] {
        for &batch in batches {
            let x = Tensor::randn(0f32, 1.0, (batch, 3, h, w), &device).unwrap();
            group.throughput(Throughput::Elements(batch as u64));
            group.bench_function(format!("{h}x{w}_batch{batch}_{compute:?}"), |b| {
                b.iter(|| {
                    let out = encoder.forward(&x).unwrap();
                    device.synchronize().unwrap();
                    out
                });
            });
        }
    }
    if device.is_cpu() {
        // candle's op-by-op path on the same CPU, for the ratio in one run.
        let candle = Encoder::load_with_ops(
            &path,
            EncoderConfig::default(),
            &device,
            Ops::Candle(compute),
        )
        .unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 266, 476), &device).unwrap();
        group.throughput(Throughput::Elements(1));
        group.bench_function("266x476_batch1_F32_candle_ops", |b| {
            b.iter(|| candle.forward(&x).unwrap());
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
