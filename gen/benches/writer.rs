//! The writer thread's work per rendered 544 x 960 frame: PNG encoding, and one whole frame
//! through `SequenceWriter` (depth coded with its preview, or plain 32FC1), on frames `gen`
//! rendered from the scenes `depthgen gen --bench` flies (seed 2: corridor, warehouse, room).
//! Rendered frames compress far worse than the synthetic scene of
//! `cargo bench -p depthgen-datasets --bench writer`, so this is the figure to set beside
//! `gen --bench`'s `png_ms_per_frame + write_ms_per_frame` (which also pay for sharing the
//! cores with the renderer). `cargo bench -p depthgen-gen --bench writer`.

use std::collections::BTreeMap;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_datasets::image::encode_png_rgb;
use depthgen_datasets::reader::Frame;
use depthgen_datasets::writer::{CameraFrame, Transform};
use depthgen_datasets::{DepthStorage, SequenceReader, SequenceWriter, WriterOptions};
use depthgen_deploy::PinholeCamera;
use depthgen_gen::{GenConfig, RunOptions};

/// 20 frames of each of the bench's three sequences, rendered and read back.
fn rendered_frames(cfg: &GenConfig) -> (PinholeCamera, Vec<Frame>) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let report = depthgen_gen::generate(cfg, dir.path(), &RunOptions::default())
        .expect("generating the bench scenes (needs EGL: scripts/bootstrap.sh)");
    let mut camera = None;
    let mut frames = Vec::new();
    for entry in &report.manifest.sequences {
        let mut reader = SequenceReader::open(&dir.path().join(&entry.file)).expect("a sequence");
        camera = Some(reader.camera().expect("a calibration"));
        frames.extend(reader.frames().map(|f| f.expect("a frame")));
    }
    (camera.expect("three sequences"), frames)
}

fn writer(c: &mut Criterion) {
    let cfg = GenConfig {
        seed: 2,
        sequences: 3,
        frames: 20,
        ..GenConfig::default()
    };
    let (camera, frames) = rendered_frames(&cfg);
    let pngs: Vec<Vec<u8>> = frames
        .iter()
        .map(|f| {
            let mut png = Vec::new();
            encode_png_rgb(
                &f.rgb,
                camera.width,
                camera.height,
                cfg.output.png,
                &mut png,
            )
            .expect("an RGB frame encodes");
            png
        })
        .collect();
    let tf = Transform {
        translation: [0.1, 0.0, 0.0],
        rotation: [0.5, -0.5, 0.5, -0.5],
    };

    let mut group = c.benchmark_group("rendered_544x960");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    let mut png = Vec::new();
    let mut k = 0;
    group.bench_function("png", |b| {
        b.iter(|| {
            k = (k + 1) % frames.len();
            let rgb = std::hint::black_box(&frames[k].rgb);
            encode_png_rgb(rgb, camera.width, camera.height, cfg.output.png, &mut png).unwrap();
        });
    });
    for storage in [DepthStorage::Coded, DepthStorage::Raw32] {
        let name = format!("frame_{storage:?}").to_lowercase();
        group.bench_function(&name, |b| {
            let dir = tempfile::tempdir().unwrap();
            let options = WriterOptions {
                depth: storage,
                ..cfg.output.writer_options()
            };
            let mut writer = SequenceWriter::create(&dir.path().join("b.mcap"), &options).unwrap();
            let mut t = 0u64;
            b.iter(|| {
                t += 16_666_667;
                let k = (t / 16_666_667) as usize % frames.len();
                let f = &frames[k];
                writer
                    .write_camera_frame(&CameraFrame {
                        time_ns: t,
                        png: &pngs[k],
                        depth: &f.depth,
                        camera: &camera,
                        state: &f.state,
                        labels: &f.labels,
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
