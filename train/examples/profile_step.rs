use std::time::Instant;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use depthgen_datasets::Split;
use depthgen_train::data::{self, synthetic};
use depthgen_train::model::{DepthModel, bins_tensor};
use depthgen_train::trainer::{self, TrainConfig};

fn main() {
    let data = synthetic(2, 40, 384, (19, 34), 1);
    let ad = Device::flex().autodiff();
    let cfg = TrainConfig { batch: 16, ..TrainConfig::default() };
    let samples = data::samples(&data, Split::Train, cfg.history, cfg.stride);
    let batch = &samples[..16];
    let bins_m = trainer::bins_m(&cfg, &data);
    let bins = bins_tensor(&bins_m, &ad);
    let shape = trainer::model_shape(&cfg, &data);
    let model = DepthModel::new(&ad, &shape);
    for _ in 0..4 {
        let t0 = Instant::now();
        let (x, y) = data::assemble(&data, batch, 4, 1);
        let t1 = Instant::now();
        let input = Tensor::<4>::from_data(TensorData::new(x, [16, 1536, 19, 34]), &ad);
        let t = Tensor::<3>::from_data(TensorData::new(y, [16, 4, 7]), &ad);
        let pred = model.forward(input, &bins);
        let loss = (pred - t).abs().mean();
        let lv = loss.clone().into_scalar::<f32>();
        let t2 = Instant::now();
        let g = loss.backward();
        let grads = GradientsParams::from_grads(g, &model);
        let t3 = Instant::now();
        println!("assemble {:.1} ms  forward {:.1} ms  backward {:.1} ms  loss {lv} grads {}", (t1-t0).as_secs_f64()*1e3, (t2-t1).as_secs_f64()*1e3, (t3-t2).as_secs_f64()*1e3, grads.len());
    }
    // stem only
    let dev = Device::flex();
    let x = Tensor::<3>::random([16, 1536, 646], burn::tensor::Distribution::Default, &dev);
    let w = Tensor::<3>::random([1, 96, 1536], burn::tensor::Distribution::Default, &dev);
    for _ in 0..3 {
        let t0 = Instant::now();
        let y = w.clone().matmul(x.clone());
        let _ = y.into_data();
        println!("stem matmul fwd {:.1} ms", t0.elapsed().as_secs_f64()*1e3);
    }
    let _ = model.valid();
}
