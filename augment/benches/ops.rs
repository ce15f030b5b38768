//! Per-op time on a 544 x 960 RGB frame, one thread: `cargo bench -p depthgen-augment --bench ops`.
//! torchvision on the same image and machine: `augment/benches/torchvision_bench.py`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_augment::{RgbImage, ops};

fn frame() -> RgbImage {
    let (w, h) = (960u32, 544u32);
    // Deterministic texture with saturated and grey regions (same recipe as the Python script).
    let data = (0..w * h)
        .flat_map(|i| {
            let (x, y) = (i % w, i / w);
            [
                (x * 7 + y * 3) as u8,
                ((x * 5) ^ (y * 11)) as u8,
                ((x + 2 * y) / 3) as u8,
            ]
        })
        .collect();
    RgbImage::new(w, h, data).expect("sizes match")
}

fn bench(c: &mut Criterion) {
    let img = frame();
    let mut g = c.benchmark_group("augment_544x960");
    g.throughput(Throughput::Elements(1));
    g.bench_function("brightness", |b| {
        b.iter(|| ops::adjust_brightness(&img, 1.2).unwrap());
    });
    g.bench_function("contrast", |b| {
        b.iter(|| ops::adjust_contrast(&img, 1.2).unwrap());
    });
    g.bench_function("saturation", |b| {
        b.iter(|| ops::adjust_saturation(&img, 1.2).unwrap());
    });
    g.bench_function("hue", |b| b.iter(|| ops::adjust_hue(&img, 0.1).unwrap()));
    g.bench_function("gaussian_blur_k3", |b| {
        b.iter(|| ops::gaussian_blur(&img, 3, 1.0).unwrap());
    });
    g.bench_function("erase", |b| {
        b.iter(|| ops::erase(&img, 100, 200, 40, 30, [0.0; 3]).unwrap());
    });
    g.bench_function("grayscale", |b| b.iter(|| ops::rgb_to_grayscale(&img)));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
