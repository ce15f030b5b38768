//! Encoder images/s at 266x476 and 518x518, batch 1 and 4, with random weights of the real
//! ViT-S/14 shapes (official names): `cargo bench -p depthgen-train --bench encoder`.
//! The CPU runs the fused f32 kernels (and, for the ratio, candle's op-by-op path once). With `--features cuda` and DEPTHGEN_BENCH_DEVICE=cuda it
//! runs on the GPU with f16 products (DEPTHGEN_BENCH_COMPUTE=f32 for f32) at batch 64 and 256.
//! `machine/fma_peak` is the CPU's f32 FMA peak (`depthgen_train::peak`, in FLOP/s as
//! criterion's elements/s), the ceiling any f32 matrix product here meets:
//! `cargo bench -p depthgen-train --bench encoder -- fma_peak`.

use candle_core::{Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_train::{Compute, Encoder, EncoderConfig, Ops};

fn bench(c: &mut Criterion) {
    let device = match std::env::var("DEPTHGEN_BENCH_DEVICE").as_deref() {
        Ok("cuda") => Device::new_cuda(0).expect("CUDA device"),
        _ => Device::Cpu,
    };
    let path = std::env::temp_dir().join("depthgen-vits-random.safetensors");
    depthgen_train::encoder::write_random_vits(&path).unwrap();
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

/// The FMA peak of each vector width the CPU has, on one thread and on all of rayon's.
fn fma_peak(c: &mut Criterion) {
    use depthgen_train::peak::FmaIsa;
    let mut group = c.benchmark_group("machine/fma_peak");
    group.sample_size(10);
    for isa in FmaIsa::available() {
        for threads in [1, rayon::current_num_threads()] {
            group.throughput(Throughput::Elements(isa.flops_per_run() * threads as u64));
            group.bench_function(format!("{}-lanes/threads{threads}", isa.lanes()), |b| {
                b.iter(|| depthgen_train::peak::fma_runs(isa, threads));
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench, fma_peak);
criterion_main!(benches);
