//! Decoder training samples/s (batch 16, history 4, 384 x 19 x 34 features, every variant) and
//! decode time per grid (eval mode, batch 1) on burn's Flex CPU backend:
//! `cargo bench -p depthgen-train --bench decoder`.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_datasets::Split;
use depthgen_train::data::{self, synthetic};
use depthgen_train::model::{DecoderKind, DepthModel, bins_tensor};
use depthgen_train::optim::AdamW;
use depthgen_train::trainer::{self, LossInputs, TrainConfig, train_step};

fn bench(c: &mut Criterion) {
    let data = synthetic(2, 40, 384, (19, 34), 1);
    let device = Device::flex();
    let ad = device.clone().autodiff();
    for decoder in [
        DecoderKind::Depthwise,
        DecoderKind::Pool,
        DecoderKind::Vanilla,
    ] {
        let cfg = TrainConfig {
            decoder,
            batch: 16,
            ..TrainConfig::default()
        };
        let samples = data::samples(&data, Split::Train, &cfg.history_window());
        let batch = &samples[..cfg.batch];
        let bins_m = trainer::bins_m(&cfg, &data);
        let bins = bins_tensor(&bins_m, &ad);
        let li = LossInputs {
            kind: cfg.loss,
            bins: &bins,
            bins_m: &bins_m,
            band_weights: [1.0; 4],
        };
        let shape = trainer::model_shape(&cfg, &data);
        let mut model = Some(DepthModel::new(&ad, &shape));
        let mut adamw = AdamW::new(cfg.adamw);
        let mut group = c.benchmark_group(format!("train_step/{decoder}"));
        group.sample_size(10);
        group.throughput(Throughput::Elements(cfg.batch as u64));
        group.bench_function("batch16", |b| {
            b.iter(|| {
                let m = model.take().expect("model");
                let (m, _) =
                    train_step(m, &mut adamw, &data, batch, &cfg, &li, 3e-4, &ad).expect("step");
                model = Some(m);
            });
        });
        group.finish();

        let eval = DepthModel::new(&device, &shape).valid();
        let bins = bins_tensor(&bins_m, &device);
        let x = Tensor::<4>::zeros([1, cfg.history * 384, 19, 34], &device);
        let mut group = c.benchmark_group(format!("decode/{decoder}"));
        group.throughput(Throughput::Elements(1));
        group.bench_function("batch1", |b| {
            b.iter(|| eval.forward(x.clone(), &bins).into_data());
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
