//! The decoder, its training loop and metrics, on small synthetic feature sets.

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use depthgen_datasets::Split;
use depthgen_train::data::{self, FrameInputs, HistoryWindow, Sample, TrainData};
use depthgen_train::metrics::{MetricsAccumulator, cells_in_box, d_from_grid};
use depthgen_train::model::{
    DecoderKind, DepthModel, EncoderKind, ModelShape, SCRATCH_CHANNELS, bins_tensor, expected_depth,
};
use depthgen_train::optim::{self, Schedule, learning_rate};
use depthgen_train::trainer::{self, LossKind, TrainConfig, TrainOptions, nearest_bin};

fn synthetic(
    sequences: usize,
    frames: usize,
    c: usize,
    hw: (usize, usize),
    seed: u64,
) -> TrainData {
    data::synthetic(sequences, frames, c, hw, seed)
}

fn tiny_config() -> TrainConfig {
    TrainConfig {
        history: 2,
        batch: 4,
        epochs: 2,
        lr: 3e-3,
        seed: 7,
        ..TrainConfig::default()
    }
}

#[test]
fn bins_and_expectation_by_hand() {
    let device = Device::flex();
    let bins_m = depthgen_deploy::collision::depth_bins(8, 0.01, 10.0);
    // b_k = 0.01 * 1000^(k/7): b_0 = 0.01, b_7 = 10, b_1 = 0.01 * 1000^(1/7) = 0.026827.
    assert!((bins_m[0] - 0.01).abs() < 1e-12 && (bins_m[7] - 10.0).abs() < 1e-9);
    assert!((bins_m[1] - 0.026_826_957_952_797_25).abs() < 1e-12);
    let bins = bins_tensor(&bins_m, &device);
    // Equal logits: the mean of the bins. One dominant logit: that bin.
    let mut logits = vec![0.0f32; 8 * 2];
    logits[3 * 2 + 1] = 50.0;
    let t = Tensor::<4>::from_data(TensorData::new(logits, [1, 8, 1, 2]), &device);
    let d = expected_depth(t, &bins)
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let mean = bins_m.iter().sum::<f64>() / 8.0;
    assert!((f64::from(d[0]) - mean).abs() < 1e-5, "{} vs {mean}", d[0]);
    assert!(
        (f64::from(d[1]) - bins_m[3]).abs() < 1e-5,
        "{} vs {}",
        d[1],
        bins_m[3]
    );
    // Two logits log 1 and log 3 on bins 0 and 7: 0.25 b_0 + 0.75 b_7.
    let mut logits = vec![-100.0f32; 8];
    logits[0] = 0.0;
    logits[7] = 3.0f32.ln();
    let t = Tensor::<4>::from_data(TensorData::new(logits, [1, 8, 1, 1]), &device);
    let d = expected_depth(t, &bins)
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!((f64::from(d[0]) - (0.25 * 0.01 + 0.75 * 10.0)).abs() < 1e-4);
    assert_eq!(nearest_bin(9.0, &bins_m), 7);
    assert_eq!(nearest_bin(0.027, &bins_m), 1);
}

#[test]
fn windows_never_cross_a_sequence_start() {
    assert_eq!(data::window_ends(10, 4, 1), 3..10);
    assert_eq!(data::window_ends(10, 4, 2), 6..10);
    assert_eq!(data::window_ends(3, 4, 1), 3..3);
    assert_eq!(
        data::window_frames(9, 4, 2).collect::<Vec<_>>(),
        vec![3, 5, 7, 9]
    );
    let d = synthetic(3, 6, 2, (2, 3), 1);
    let window = |frames, stride| HistoryWindow {
        frames,
        stride,
        spacing_s: None,
    };
    let s = data::samples(&d, Split::Train, &window(3, 2));
    // Two train sequences of 6 frames, windows end at 4 and 5 in each.
    assert_eq!(
        s,
        vec![
            Sample {
                sequence: 0,
                frame: 4
            },
            Sample {
                sequence: 0,
                frame: 5
            },
            Sample {
                sequence: 1,
                frame: 4
            },
            Sample {
                sequence: 1,
                frame: 5
            }
        ]
    );
    // Batch layout: frames oldest first, stacked on channels; target = grid at t.
    let (x, y) = data::assemble(&d, &s[1..2], &window(3, 2));
    let FrameInputs::F32(v) = &d.sequences[0].inputs else {
        unreachable!()
    };
    let pf = 2 * 2 * 3;
    assert_eq!(x.len(), 3 * pf);
    for (j, f) in [1usize, 3, 5].into_iter().enumerate() {
        assert_eq!(&x[j * pf..(j + 1) * pf], &v[f * pf..(f + 1) * pf]);
    }
    assert_eq!(&y[..], &d.sequences[0].grids[5 * 28..6 * 28]);
}

#[test]
fn a_spacing_in_seconds_spans_the_same_time_at_every_frame_rate() {
    // Sequence 0 at 60 Hz, sequence 1 at 30 Hz (the generator's and the flights' cameras), 13
    // frames each; a 0.1 s spacing is 6 frames at 60 Hz and 3 at 30 Hz.
    let mut d = synthetic(3, 13, 2, (2, 3), 5);
    d.sequences[1].times_ns = (0..13).map(|t| t * 33_333_333).collect();
    assert!((d.sequences[0].rate_hz().unwrap() - 60.0).abs() < 1e-3);
    assert!((d.sequences[1].rate_hz().unwrap() - 30.0).abs() < 1e-3);
    let window = HistoryWindow {
        frames: 3,
        stride: 1,
        spacing_s: Some(0.1),
    };
    assert_eq!(d.sequences[0].stride(&window), 6);
    assert_eq!(d.sequences[1].stride(&window), 3);
    let s = data::samples(&d, Split::Train, &window);
    let ends: Vec<(usize, usize)> = s.iter().map(|s| (s.sequence, s.frame)).collect();
    let expected: Vec<(usize, usize)> = (12..13)
        .map(|t| (0, t))
        .chain((6..13).map(|t| (1, t)))
        .collect();
    assert_eq!(ends, expected);
    // The window ending at frame 12 of the 30 Hz sequence holds frames 6, 9 and 12.
    let last = [Sample {
        sequence: 1,
        frame: 12,
    }];
    let (x, _) = data::assemble(&d, &last, &window);
    let FrameInputs::F32(v) = &d.sequences[1].inputs else {
        unreachable!()
    };
    let pf = 2 * 2 * 3;
    for (j, f) in [6usize, 9, 12].into_iter().enumerate() {
        assert_eq!(&x[j * pf..(j + 1) * pf], &v[f * pf..(f + 1) * pf]);
    }
    // A jittered clock (frames 32 and 34 ms apart, four of each) takes its upper median
    // interval; a dropped frame (one 66 ms gap) does not move it; one frame has no rate.
    let jitter: Vec<u64> = (0..9u64)
        .map(|t| t * 33_000_000 + (t % 2) * 1_000_000)
        .collect();
    assert!((data::frame_rate_hz(&jitter).unwrap() - 1e9 / 34e6).abs() < 1e-9);
    let dropped: Vec<u64> = [0u64, 1, 2, 4, 5, 6]
        .iter()
        .map(|t| t * 33_333_333)
        .collect();
    assert!((data::frame_rate_hz(&dropped).unwrap() - 30.0).abs() < 1e-3);
    assert_eq!(data::frame_rate_hz(&[5]), None);
    assert_eq!(window.stride_at(None), 1);
}

#[test]
fn the_flying_ring_serves_the_training_window_and_repeats_the_first_frame() {
    // Three frames two apart: the first frame fills the ring; after frames 0..=5 the window is
    // frames 1, 3 and 5, oldest first, as `samples` draws them from a sequence.
    let mut ring = data::HistoryRing::new(3, 2);
    assert_eq!(ring.push(vec![0.0, 0.5]), [0.0, 0.5, 0.0, 0.5, 0.0, 0.5]);
    let mut window = Vec::new();
    for t in 1..=5 {
        window = ring.push(vec![t as f32, t as f32 + 0.5]);
    }
    assert_eq!(window, [1.0, 1.5, 3.0, 3.5, 5.0, 5.5]);
    // One frame, any stride: the newest only.
    let mut single = data::HistoryRing::new(1, 4);
    single.push(vec![1.0]);
    assert_eq!(single.push(vec![2.0]), [2.0]);
}

#[test]
fn metrics_on_hand_computed_grids() {
    let mut target = vec![1.0f32; 28];
    target[0] = 0.5;
    target[27] = 8.0;
    let mut pred = target.clone();
    pred[0] = 1.0; // error 0.5 on a 0.5 m cell (band 0-1)
    pred[27] = 6.0; // error 2 on an 8 m cell (band 5-10)
    let mut acc = MetricsAccumulator::new(28);
    acc.add(&pred, &target, 1.0, &[0, 1]);
    let m = acc.finish();
    assert!((m.mae_m - 2.5 / 28.0).abs() < 1e-9);
    assert!((m.rmse_m - ((0.25 + 4.0) / 28.0f64).sqrt()).abs() < 1e-9);
    assert!((m.abs_rel - (1.0 + 0.25) / 28.0).abs() < 1e-9);
    // delta: 0.5 -> 1.0 is ratio 2, 8 -> 6 is 1.333: both fail; 26 of 28 pass.
    assert!((m.delta1 - 26.0 / 28.0).abs() < 1e-9);
    assert!((m.min_error_m - 0.5).abs() < 1e-9); // min 1.0 vs 0.5
    assert!((m.max_error_m - 2.0).abs() < 1e-9); // max 6 vs 8
    assert!((m.mean_error_m - (0.5 - 2.0f64).abs() / 28.0).abs() < 1e-6);
    // d from cells 0 and 1 of the prediction: min(1.0, 1.0) = 1.0 vs label 1.0.
    assert!(m.d_error_m.abs() < 1e-9);
    assert_eq!(m.bands[0].cells, 1);
    assert!((m.bands[0].mae_m - 0.5).abs() < 1e-9);
    assert_eq!(m.bands[1].cells, 26);
    assert!((m.bands[3].mae_m - 2.0).abs() < 1e-9);
    // A 960 x 544 image: columns are 137.1 px wide (u 300..660 touches columns 2, 3, 4: 274..685
    // px), rows 136 px (v 150..390 touches rows 1, 2).
    let cells = cells_in_box([300.0, 150.0, 660.0, 390.0], (4, 7), (960, 544));
    assert_eq!(cells, vec![9, 10, 11, 16, 17, 18]);
    assert_eq!(d_from_grid(&target, &[], 10.0), 10.0);
}

#[test]
fn learning_rate_schedules() {
    assert_eq!(learning_rate(Schedule::Constant, 1e-3, 50, 100, 0), 1e-3);
    assert!((learning_rate(Schedule::Cosine, 1e-3, 0, 100, 10) - 1e-4).abs() < 1e-12);
    assert!((learning_rate(Schedule::Cosine, 1e-3, 10, 110, 10) - 1e-3).abs() < 1e-12);
    assert!((learning_rate(Schedule::Cosine, 1e-3, 60, 110, 10) - 0.5e-3).abs() < 1e-12);
    assert!(learning_rate(Schedule::Cosine, 1e-3, 110, 110, 10).abs() < 1e-12);
}

#[test]
fn every_variant_builds_and_outputs_the_grid() {
    let device = Device::flex();
    let bins = bins_tensor(
        &depthgen_deploy::collision::depth_bins(8, 0.01, 10.0),
        &device,
    );
    for decoder in [
        DecoderKind::Vanilla,
        DecoderKind::Pool,
        DecoderKind::Depthwise,
    ] {
        let shape = ModelShape {
            decoder,
            encoder: EncoderKind::Cached,
            history: 2,
            feature_channels: 8,
            feature_hw: (19, 34),
            bins: 8,
            grid: (4, 7),
            fused_history: false,
            scratch_channels: SCRATCH_CHANNELS,
        };
        let model = DepthModel::new(&device, &shape).valid();
        let x = Tensor::<4>::zeros([3, 16, 19, 34], &device);
        let d = model.forward(x, &bins);
        assert_eq!(d.dims(), [3, 4, 7], "{decoder}");
        let v = d.into_data().try_to_vec::<f32>().unwrap();
        assert!(v.iter().all(|&x| (0.01..=10.0).contains(&x)), "{decoder}");
    }
}

#[test]
fn weights_round_trip_through_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    let d = synthetic(2, 6, 4, (19, 34), 3);
    let cfg = TrainConfig {
        epochs: 1,
        ..tiny_config()
    };
    trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        dir.path(),
        &TrainOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    let device = Device::flex();
    let (rc, model) = trainer::load_run(dir.path(), &device).unwrap();
    let (tensors, meta) =
        trainer::read_safetensors(&dir.path().join("weights.safetensors")).unwrap();
    assert_eq!(optim::named_tensors(&model), tensors);
    assert!(meta["config"].contains("\"history\":2"));
    assert!(tensors.contains_key("decoder.head.weight"));
    assert!(tensors.contains_key("decoder.blocks.0.depthwise.weight"));
    assert!(tensors.contains_key("decoder.stem.0.bn.running_var"));
    assert_eq!(rc.parameters, optim::trainable_count(&model));
    // A wrong file names what is missing.
    let mut partial = tensors.clone();
    partial.remove("decoder.head.bias");
    let err = optim::load_named(DepthModel::new(&device, &rc.shape), &partial).unwrap_err();
    assert!(err.contains("decoder.head.bias"), "{err}");
    // A NaN weight (or running statistic) is named instead of evaluating to null metrics.
    for name in ["decoder.head.weight", "decoder.stem.0.bn.running_var"] {
        let mut poisoned = tensors.clone();
        poisoned.get_mut(name).unwrap().values[1] = f32::NAN;
        let err = optim::load_named(DepthModel::new(&device, &rc.shape), &poisoned).unwrap_err();
        assert!(err.contains(name) && err.contains("non-finite"), "{err}");
    }
    // Through the run folder too: `eval` and `export` load weights.safetensors this way.
    let mut poisoned = tensors.clone();
    poisoned.get_mut("decoder.head.bias").unwrap().values[0] = f32::INFINITY;
    trainer::write_safetensors(&dir.path().join("weights.safetensors"), &poisoned, &meta).unwrap();
    let err = trainer::load_run(dir.path(), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("decoder.head.bias"), "{err}");
    // A config.json declaring a huge shape is refused by name before anything is allocated.
    let cfg_path = dir.path().join("config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    for (field, value) in [("scratch_channels", 1u64 << 40), ("bins", 1 << 40)] {
        let mut hostile = config.clone();
        hostile["shape"][field] = value.into();
        std::fs::write(&cfg_path, hostile.to_string()).unwrap();
        let err = trainer::load_run(dir.path(), &device)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("shape.{field}")) && err.contains("config.json"),
            "{err}"
        );
    }
    config["shape"]["history"] = 0.into();
    std::fs::write(&cfg_path, config.to_string()).unwrap();
    let err = trainer::load_run(dir.path(), &device).unwrap_err();
    assert!(err.to_string().contains("shape.history"), "{err}");
}

#[test]
fn tiny_run_overfits() {
    // 12 windows of random features and random targets: only memorisation lowers the loss.
    let d = synthetic(1, 13, 4, (19, 34), 5);
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        epochs: 60,
        batch: 12,
        lr: 3e-3,
        adamw: optim::AdamWConfig {
            weight_decay: 0.0,
            ..Default::default()
        },
        ..tiny_config()
    };
    let report = trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        dir.path(),
        &TrainOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    let first = report.history[0].train_loss;
    let last = report.history.last().unwrap().train_loss;
    // Random targets in 0.3..9 m: the best constant is about 2.2 m off on average.
    assert!(first > 1.5, "first epoch loss {first}");
    assert!(last < 0.5, "loss after 60 epochs {last} (first {first})");
    assert!(dir.path().join("curves.png").exists());
    assert_eq!(
        std::fs::read_to_string(dir.path().join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        60
    );
}

#[test]
fn resume_after_interruption_gives_the_same_weights() {
    let d = synthetic(3, 8, 4, (19, 34), 9);
    let cfg = TrainConfig {
        epochs: 3,
        schedule: Schedule::Cosine,
        warmup_steps: 2,
        clip_norm: Some(1.0),
        loss: LossKind::CeL1,
        ..tiny_config()
    };
    let straight = tempfile::tempdir().unwrap();
    trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        straight.path(),
        &TrainOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    let resumed = tempfile::tempdir().unwrap();
    let stop = TrainOptions {
        resume: false,
        gpu: false,
        stop_after_epochs: Some(1),
        init: None,
    };
    trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        resumed.path(),
        &stop,
        &mut |_| {},
    )
    .unwrap();
    // Without --resume an existing run is refused.
    let again = trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        resumed.path(),
        &TrainOptions::default(),
        &mut |_| {},
    );
    assert!(again.unwrap_err().to_string().contains("--resume"));
    let resume = TrainOptions {
        resume: true,
        gpu: false,
        stop_after_epochs: None,
        init: None,
    };
    let report = trainer::train(
        &cfg,
        Path::new("synthetic"),
        &d,
        resumed.path(),
        &resume,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(report.epochs_done, 3);
    let a = std::fs::read(straight.path().join("checkpoint.safetensors")).unwrap();
    let b = std::fs::read(resumed.path().join("checkpoint.safetensors")).unwrap();
    assert!(
        a == b,
        "resumed checkpoint differs from the uninterrupted one"
    );
    let la: Vec<String> = std::fs::read_to_string(straight.path().join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            l.split("\"train_samples_per_s\"")
                .next()
                .unwrap()
                .to_string()
        })
        .collect();
    let lb: Vec<String> = std::fs::read_to_string(resumed.path().join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            l.split("\"train_samples_per_s\"")
                .next()
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(la, lb);
}

/// The GPU path (burn wgpu; on a server the GPU, here Mesa's lavapipe Vulkan device with
/// `CUBECL_WGPU_DEFAULT_DEVICE=Cpu`): epoch 2 resumed on the GPU from a CPU checkpoint gives the
/// loss and weights of epoch 2 on the CPU, up to float reassociation.
/// `cargo test -p depthgen-train --features wgpu --test decoder gpu_`
#[cfg(feature = "wgpu")]
#[test]
fn gpu_epoch_matches_the_cpu_epoch() {
    let d = synthetic(3, 8, 4, (19, 34), 9);
    let cfg = TrainConfig {
        epochs: 2,
        clip_norm: Some(1.0),
        ..tiny_config()
    };
    let run = |dir: &Path, gpu: bool, stop: Option<usize>| {
        let opts = TrainOptions {
            resume: stop.is_none(),
            gpu,
            stop_after_epochs: stop,
            init: None,
        };
        trainer::train(&cfg, Path::new("synthetic"), &d, dir, &opts, &mut |_| {}).unwrap()
    };
    let cpu = tempfile::tempdir().unwrap();
    run(cpu.path(), false, Some(1));
    let gpu = tempfile::tempdir().unwrap();
    for f in ["config.json", "checkpoint.safetensors", "metrics.jsonl"] {
        std::fs::copy(cpu.path().join(f), gpu.path().join(f)).unwrap();
    }
    let on_cpu = run(cpu.path(), false, None);
    let on_gpu = run(gpu.path(), true, None);
    let (a, b) = (&on_cpu.history[1], &on_gpu.history[1]);
    let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-9);
    assert!(
        rel(a.train_loss, b.train_loss) < 1e-3,
        "train loss {} vs {}",
        a.train_loss,
        b.train_loss
    );
    assert!(rel(a.val_mae_m.unwrap(), b.val_mae_m.unwrap()) < 1e-3);
    let (wa, _) = trainer::read_safetensors(&cpu.path().join("weights.safetensors")).unwrap();
    let (wb, _) = trainer::read_safetensors(&gpu.path().join("weights.safetensors")).unwrap();
    assert_eq!(wa.keys().collect::<Vec<_>>(), wb.keys().collect::<Vec<_>>());
    // Adam moves a weight by about lr a step whatever its gradient's size, so where a gradient is
    // float noise (e.g. a BN shift feeding a residual) the two devices may step apart by up to
    // lr per step: bound each weight by half of that, and the whole model by 0.1% in L2 (measured
    // on lavapipe: 3.4e-5, worst weight 6e-4 against a bound of 6e-3).
    let steps = (b.step - on_gpu.history[0].step) as f32;
    let bound = 0.5 * cfg.lr as f32 * steps;
    let (mut d2, mut n2) = (0f64, 0f64);
    for (name, ta) in &wa {
        let tb = &wb[name];
        assert_eq!(ta.shape, tb.shape, "{name}");
        for (x, y) in ta.values.iter().zip(&tb.values) {
            assert!((x - y).abs() < bound, "{name}: {x} vs {y} (bound {bound})");
            d2 += f64::from(x - y).powi(2);
            n2 += f64::from(*x).powi(2);
        }
    }
    let rel_l2 = (d2 / n2).sqrt();
    assert!(rel_l2 < 1e-3, "weights differ by {rel_l2} in relative L2");
}

/// Cells an import marks unmeasured (`grid_valid` false) are left out of the training loss,
/// the baseline and the band weights: their targets can be anything and the trained weights
/// are the same to the bit, for every loss; counted as measured, the same garbage changes them.
#[test]
fn unmeasured_cells_do_not_train() {
    let weights_after = |data: &TrainData, loss: LossKind| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = TrainConfig {
            epochs: 1,
            loss,
            ..tiny_config()
        };
        trainer::train(
            &cfg,
            Path::new("synthetic"),
            data,
            dir.path(),
            &TrainOptions::default(),
            &mut |_| {},
        )
        .unwrap();
        let (_, model) = trainer::load_run(dir.path(), &Device::flex()).unwrap();
        optim::named_tensors(&model)
    };
    let clean = {
        let mut d = synthetic(2, 8, 4, (19, 34), 5);
        for seq in &mut d.sequences {
            // Every third cell unmeasured (a hole pattern across rows and columns).
            for (i, m) in seq.measured.iter_mut().enumerate() {
                *m = i % 3 != 0;
            }
        }
        d
    };
    let mut garbage = clean.clone();
    for seq in &mut garbage.sequences {
        for (i, g) in seq.grids.iter_mut().enumerate() {
            if i % 3 == 0 {
                *g = 0.01 + (i % 7) as f32 * 1.3;
            }
        }
    }
    for loss in [
        LossKind::L1,
        LossKind::WeightedL1,
        LossKind::CeL1,
        LossKind::SafeL1,
    ] {
        assert_eq!(
            weights_after(&clean, loss),
            weights_after(&garbage, loss),
            "{loss:?}"
        );
    }
    let mut counted = garbage.clone();
    for seq in &mut counted.sequences {
        seq.measured.iter_mut().for_each(|m| *m = true);
    }
    assert_ne!(
        weights_after(&garbage, LossKind::L1),
        weights_after(&counted, LossKind::L1)
    );
}
