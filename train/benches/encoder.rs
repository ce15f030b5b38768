//! Encoder images/s at 266x476 and 518x518, batch 1 and 4, with random weights of the real
//! ViT-S/14 shapes (official names): `cargo bench -p depthgen-train --bench encoder`.
//! The CPU runs the fused f32 kernels (and, for the ratio, candle's op-by-op path once). With `--features cuda` and DEPTHGEN_BENCH_DEVICE=cuda it
//! runs on the GPU with f16 products (DEPTHGEN_BENCH_COMPUTE=f32 for f32) at batch 64 and 256.
//! `machine/fma_peak` is the CPU's f32 FMA peak (12 independent AVX2 FMA chains a thread, in
//! FLOP/s as criterion's elements/s), the ceiling any f32 matrix product here meets:
//! `cargo bench -p depthgen-train --bench encoder -- fma_peak`.
#![allow(unsafe_code)] // the FMA loop runs behind a run-time AVX2 + FMA check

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

/// FLOPs of one `fma_chains` call: 12 chains of 8-lane FMAs (2 FLOPs a lane).
#[cfg(target_arch = "x86_64")]
const FMA_FLOPS: u64 = FMA_STEPS * 12 * 8 * 2;
#[cfg(target_arch = "x86_64")]
const FMA_STEPS: u64 = 2_000_000;

/// Twelve independent FMA chains (more than FMA latency x FMA units on current x86 cores), so
/// the loop runs at the FMA units' throughput.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_chains(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7 * seed));
    let mut c = [_mm256_set1_ps(seed); 12];
    let [mut c0, mut c1, mut c2, mut c3, mut c4, mut c5] = [c[0], c[1], c[2], c[3], c[4], c[5]];
    let [mut c6, mut c7, mut c8, mut c9, mut c10, mut c11] = [c[6], c[7], c[8], c[9], c[10], c[11]];
    for _ in 0..FMA_STEPS {
        c0 = _mm256_fmadd_ps(a, c0, b);
        c1 = _mm256_fmadd_ps(a, c1, b);
        c2 = _mm256_fmadd_ps(a, c2, b);
        c3 = _mm256_fmadd_ps(a, c3, b);
        c4 = _mm256_fmadd_ps(a, c4, b);
        c5 = _mm256_fmadd_ps(a, c5, b);
        c6 = _mm256_fmadd_ps(a, c6, b);
        c7 = _mm256_fmadd_ps(a, c7, b);
        c8 = _mm256_fmadd_ps(a, c8, b);
        c9 = _mm256_fmadd_ps(a, c9, b);
        c10 = _mm256_fmadd_ps(a, c10, b);
        c11 = _mm256_fmadd_ps(a, c11, b);
    }
    c = [c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11];
    let mut sum = [0f32; 8];
    for v in c {
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` holds 8 f32, what one unaligned 256-bit store writes.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), v) };
        for (s, l) in sum.iter_mut().zip(lanes) {
            *s += l;
        }
    }
    sum.iter().sum()
}

/// The FMA peak on one thread and on all of rayon's.
fn fma_peak(c: &mut Criterion) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        let mut group = c.benchmark_group("machine/fma_peak");
        group.sample_size(10);
        for threads in [1, rayon::current_num_threads()] {
            group.throughput(Throughput::Elements(FMA_FLOPS * threads as u64));
            group.bench_function(format!("threads{threads}"), |b| {
                b.iter(|| {
                    std::thread::scope(|s| {
                        let runs: Vec<_> = (0..threads)
                            .map(|t| {
                                // SAFETY: AVX2 and FMA were detected above.
                                s.spawn(move || unsafe { fma_chains(1.0 + t as f32) })
                            })
                            .collect();
                        runs.into_iter()
                            .map(|r| r.join().unwrap_or(0.0))
                            .sum::<f32>()
                    })
                });
            });
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = c;
}

criterion_group!(benches, bench, fma_peak);
criterion_main!(benches);
