//! Writer cost per 544 x 960 frame: the lossless depth codec, the 16-bit preview, and a whole
//! camera frame through `SequenceWriter` (PNG given) with the depth coded or as plain 32FC1.
//! `cargo bench -p depthgen-datasets --bench writer`. Compare with `depthgen gen --bench`, whose
//! `write_ms_per_frame` is this work while the renderer shares the cores.

use std::collections::BTreeMap;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_datasets::image::{PngLevel, encode_png_rgb};
use depthgen_datasets::writer::{CameraFrame, Transform};
use depthgen_datasets::{
    DepthStorage, DroneState, Labels, SequenceWriter, WriterOptions, depth_codec,
};
use depthgen_deploy::{CollisionModel, PinholeCamera};

/// A floor, a slanted wall and a box, as perspective depth (1/z affine on planes), some +inf.
fn scene(w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let (u, v) = ((i % w) as f32, (i / w) as f32);
            if v < 20.0 {
                f32::INFINITY
            } else if (400.0..560.0).contains(&u) && (200.0..330.0).contains(&v) {
                1.0 / (0.8 - 0.0002 * u)
            } else if v > 300.0 {
                1.0 / (0.002 * (v - 272.0))
            } else {
                1.0 / (0.1 + 0.0003 * u)
            }
        })
        .collect()
}

fn writer(c: &mut Criterion) {
    let (w, h) = (960usize, 544usize);
    let camera = PinholeCamera::from_fovy(w as u32, h as u32, 60.0);
    let depth = scene(w, h);
    let rgb: Vec<u8> = depth
        .iter()
        .flat_map(|d| {
            let s = (255.0 / (1.0 + d.min(50.0))) as u8;
            [s, s / 2, 255 - s]
        })
        .collect();
    let mut png = Vec::new();
    encode_png_rgb(&rgb, camera.width, camera.height, PngLevel::Fast, &mut png).unwrap();
    let labels = Labels::from_depth(&CollisionModel::default(), &camera, &depth, 0.0, 2.0);
    let state = DroneState {
        p: [0.0; 3],
        v: [2.0, 0.0, 0.0],
        q: [1.0, 0.0, 0.0, 0.0],
        w: [0.0; 3],
        p_ref: [0.0; 3],
        v_ref: [2.0, 0.0, 0.0],
        yaw_ref: 0.0,
        camera_clearance_m: 1.0,
        segment: 0,
    };
    let tf = Transform {
        translation: [0.1, 0.0, 0.0],
        rotation: [0.5, -0.5, 0.5, -0.5],
    };

    let mut group = c.benchmark_group("writer_544x960");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    let mut coded = Vec::new();
    group.bench_function("depth_encode", |b| {
        b.iter(|| depth_codec::encode(std::hint::black_box(&depth), w, h, &mut coded));
    });
    group.bench_function("depth_decode", |b| {
        b.iter(|| depth_codec::decode(std::hint::black_box(&coded), w, h).unwrap());
    });
    let mut mm = Vec::new();
    group.bench_function("millimetres", |b| {
        b.iter(|| depth_codec::millimetres(std::hint::black_box(&depth), &mut mm));
    });
    for storage in [DepthStorage::Coded, DepthStorage::Raw32] {
        let name = format!("frame_{storage:?}").to_lowercase();
        group.bench_function(&name, |b| {
            let dir = tempfile::tempdir().unwrap();
            let options = WriterOptions {
                depth: storage,
                ..WriterOptions::default()
            };
            let mut writer = SequenceWriter::create(&dir.path().join("b.mcap"), &options).unwrap();
            let mut t = 0u64;
            b.iter(|| {
                t += 16_666_667;
                writer
                    .write_camera_frame(&CameraFrame {
                        time_ns: t,
                        png: &png,
                        depth: &depth,
                        camera: &camera,
                        state: &state,
                        labels: &labels,
                        world_from_body: tf,
                        body_from_camera: tf,
                    })
                    .unwrap();
            });
            writer.finish("bench", BTreeMap::new()).unwrap();
        });
    }
    group.finish();
}

criterion_group!(benches, writer);
criterion_main!(benches);
