//! Label cost per 544 x 960 frame: corridor distance, coarse grid, TTC and probability.
//! `cargo bench -p depthgen-deploy --bench labels` (target: <= 2 ms on one thread).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
use depthgen_deploy::{CollisionModel, PinholeCamera};

/// A floor, a slanted wall and a box: depths between 0.5 and 12 m, some +inf.
fn scene(camera: &PinholeCamera) -> Vec<f32> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    (0..w * h)
        .map(|i| {
            let (u, v) = ((i % w) as f32, (i / w) as f32);
            if v < 20.0 {
                f32::INFINITY
            } else if (400.0..560.0).contains(&u) && (200.0..330.0).contains(&v) {
                1.2 + 0.001 * u
            } else {
                3.0 + 6.0 * (u / w as f32) + 2.0 * (v / h as f32).sin()
            }
        })
        .collect()
}

fn labels(c: &mut Criterion) {
    let camera = PinholeCamera::from_fovy(960, 544, 60.0);
    let model = CollisionModel::default();
    let depth = scene(&camera);
    let mut group = c.benchmark_group("labels_544x960");
    group.throughput(Throughput::Elements(1));
    group.bench_function("frame", |b| {
        let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
        b.iter(|| {
            let pitch = std::hint::black_box(-0.08);
            let d = model.min_distance(&depth, &camera, pitch);
            model.coarse_grid(&depth, camera.width as usize, &mut grid);
            let c = model.collision_probability(model.ttc(d, 2.0));
            let corridor = model.corridor_box(&camera, d, pitch);
            std::hint::black_box((d, c, corridor, grid[0]))
        });
    });
    group.bench_function("min_distance", |b| {
        b.iter(|| model.min_distance(std::hint::black_box(&depth), &camera, -0.08));
    });
    group.bench_function("coarse_grid", |b| {
        let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
        b.iter(|| {
            model.coarse_grid(
                std::hint::black_box(&depth),
                camera.width as usize,
                &mut grid,
            );
        });
    });
    group.finish();
}

criterion_group!(benches, labels);
criterion_main!(benches);
