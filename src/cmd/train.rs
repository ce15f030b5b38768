//! `depthgen train`, `depthgen eval`, `depthgen ablate`: the bin-softmax decoder on cached
//! features (or the scratch baseline on RGB), trained in burn on the CPU.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use clap::builder::TypedValueParser as _;
use depthgen_datasets::Split;
use depthgen_train::ablate::{self, Vary};
use depthgen_train::data::{self, TrainData};
use depthgen_train::model::{DecoderKind, EncoderKind};
use depthgen_train::optim::{AdamWConfig, Schedule};
use depthgen_train::report;
use depthgen_train::trainer::{self, LossKind, Progress, TrainConfig, TrainOptions};
use indicatif::{ProgressBar, ProgressStyle};

/// Settings shared by `train` and `ablate`.
#[derive(Debug, Args)]
pub struct TrainFlags {
    /// Dataset folder (manifest.json, seq-*.mcap, features/); repeat to train on several at
    /// once (e.g. the generated set and recorded flights from `fly --record`), which must share
    /// camera, label model and input shape.
    #[arg(long, required_unless_present = "bench")]
    data: Vec<PathBuf>,
    /// Measure training samples/s, decode time per grid and parameters of every decoder on
    /// random 384 x 19 x 34 features (history 4, batch 16); one JSON line per decoder.
    #[arg(long)]
    bench: bool,
    /// With `--bench`: only these decoders (comma-separated; default all three).
    #[arg(long, value_delimiter = ',', requires = "bench", value_parser = clap::builder::PossibleValuesParser::new(["vanilla", "pool", "depthwise"]).try_map(|s: String| s.parse::<DecoderKind>()))]
    bench_decoders: Vec<DecoderKind>,
    /// `cached`: Depth-Anything features from `depthgen features`; `scratch`: the baseline CNN
    /// trained end to end on RGB.
    #[arg(long, default_value = "cached", value_parser = clap::builder::PossibleValuesParser::new(["cached", "scratch"]).try_map(|s: String| parse_encoder(&s)))]
    encoder: EncoderKind,
    /// Feature cache id under DATA/features/ (default: the only one).
    #[arg(long)]
    features: Option<String>,
    /// Feature grid HxW of the scratch encoder; its RGB input is 8x that (default: the
    /// 266x476 encoder input's 19x34).
    #[arg(long, default_value = "19x34", value_parser = parse_hw)]
    scratch_features: (usize, usize),
    /// Decoder architecture (thesis table 2.3).
    #[arg(long, default_value = "depthwise", value_parser = clap::builder::PossibleValuesParser::new(["vanilla", "pool", "depthwise"]).try_map(|s: String| s.parse::<DecoderKind>()))]
    decoder: DecoderKind,
    /// Frames of history the decoder sees (the newest and H - 1 before it).
    #[arg(long, default_value_t = 4)]
    history: usize,
    /// Frames between the history's frames.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Seconds between the history's frames instead of a stride in frames: each sequence's
    /// stride is this times its frame rate, and so is the flying camera's (at most 2 s).
    #[arg(long, value_name = "SECONDS", conflicts_with = "stride")]
    history_spacing: Option<f64>,
    /// Scratch encoder: stack the history's frames on the input channels and encode them
    /// together (the first convolutions see motion), instead of each frame alone.
    #[arg(long)]
    fuse_history: bool,
    /// Scratch encoder: its output channels C; its three convolutions are C/4, C/2 and C wide
    /// (a multiple of 4 in 16..=512).
    #[arg(long, default_value_t = depthgen_train::model::SCRATCH_CHANNELS)]
    scratch_channels: usize,
    /// Depth bins K of the softmax, exponentially spaced over the label range.
    #[arg(long, default_value_t = 8)]
    bins: usize,
    /// Training loss: L1 on the expected depth, band-weighted L1, cross-entropy + L1, the
    /// safety-weighted L1 (over-estimates 4x, true depth < 3 m 2x), or L1 on the log depth.
    #[arg(long, default_value = "l1", value_parser = clap::builder::PossibleValuesParser::new(["l1", "weighted-l1", "ce-l1", "safe-l1", "log-l1"]).try_map(|s: String| s.parse::<LossKind>()))]
    loss: LossKind,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    /// AdamW decoupled weight decay (PyTorch's default).
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// AdamW epsilon.
    #[arg(long, default_value_t = 1e-8)]
    eps: f64,
    /// Learning-rate schedule over the run's steps.
    #[arg(long, default_value = "constant", value_parser = clap::builder::PossibleValuesParser::new(["constant", "cosine"]).try_map(|s: String| s.parse::<Schedule>()))]
    schedule: Schedule,
    /// Linear learning-rate warm-up, optimizer steps.
    #[arg(long, default_value_t = 0)]
    warmup_steps: u64,
    /// Clip the global gradient norm.
    #[arg(long)]
    clip_norm: Option<f64>,
    /// Samples per optimizer step.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Epochs to train (with --resume: the run's own count).
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Seed of the initial weights and the sample order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train on a fixed, seeded subset of this many windows per epoch.
    #[arg(long)]
    max_train_samples: Option<usize>,
    /// The share of that subset drawn from near windows (corridor distance under --near-m):
    /// training weighted toward the obstacles a missed cell crashes into.
    #[arg(long, value_name = "SHARE")]
    near_share: Option<f64>,
    /// The corridor distance under which a window is near (--near-share), m.
    #[arg(long, default_value_t = depthgen_train::trainer::DEFAULT_NEAR_M, value_name = "M")]
    near_m: f64,
    /// `cpu` (burn Flex), or `gpu` / `cuda` (the first GPU through burn's wgpu backend, Vulkan on
    /// NVIDIA; a binary built with `--features wgpu`).
    #[arg(long = "device", default_value = "cpu", value_name = "DEVICE", value_parser = clap::builder::PossibleValuesParser::new(["cpu", "gpu", "cuda"]).try_map(|s: String| parse_gpu(&s)), action = clap::ArgAction::Set)]
    gpu: bool,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

fn parse_hw(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?}: expected HxW, e.g. 19x34"))?;
    match (h.parse::<usize>(), w.parse::<usize>()) {
        (Ok(h), Ok(w)) if h > 0 && w > 0 => Ok((h, w)),
        _ => Err(format!("{s:?}: expected HxW with positive integers")),
    }
}

/// `--device`: true for a GPU (`gpu`, or `cuda` for users coming from PyTorch).
fn parse_gpu(s: &str) -> Result<bool, String> {
    match s {
        "cpu" => Ok(false),
        "gpu" | "cuda" => Ok(true),
        other => Err(format!("{other:?}: expected cpu, gpu or cuda")),
    }
}

fn parse_encoder(s: &str) -> Result<EncoderKind, String> {
    match s {
        "cached" => Ok(EncoderKind::Cached),
        "scratch" => Ok(EncoderKind::Scratch),
        other => Err(format!(
            "unknown encoder {other:?}: expected cached or scratch"
        )),
    }
}

impl TrainFlags {
    fn config(&self) -> TrainConfig {
        TrainConfig {
            encoder: self.encoder,
            features: self.features.clone(),
            scratch_feature_hw: self.scratch_features,
            decoder: self.decoder,
            history: self.history,
            stride: self.stride,
            history_spacing_s: self.history_spacing,
            fuse_history: self.fuse_history,
            scratch_channels: self.scratch_channels,
            bins: self.bins,
            loss: self.loss,
            lr: self.lr,
            adamw: AdamWConfig {
                weight_decay: self.weight_decay,
                eps: self.eps,
                ..AdamWConfig::default()
            },
            schedule: self.schedule,
            warmup_steps: self.warmup_steps,
            clip_norm: self.clip_norm,
            batch: self.batch,
            epochs: self.epochs,
            seed: self.seed,
            max_train_samples: self.max_train_samples,
            near_share: self.near_share,
            near_m: self.near_m,
        }
    }
}

#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen train --data data/d1 --out runs/dw4 --epochs 20\n  depthgen train --data data/d1 --out runs/scratch --encoder scratch --epochs 5\n  depthgen train --data data/d1 --out runs/dw4 --epochs 20 --resume   # after an interruption"
)]
pub struct TrainArgs {
    #[command(flatten)]
    flags: TrainFlags,
    /// Run folder (config.json, weights.safetensors, checkpoint.safetensors, metrics.jsonl, curves.png).
    #[arg(long, required_unless_present = "bench")]
    out: Option<PathBuf>,
    /// Continue the run in --out from its last finished epoch.
    #[arg(long)]
    resume: bool,
    /// Start from the weights of this run folder (fine-tuning, e.g. a DAgger round on flights
    /// recorded with `fly --record`); same encoder, decoder, history and bins.
    #[arg(long, value_name = "RUN")]
    init: Option<PathBuf>,
}

#[derive(Debug, Args)]
#[command(after_help = "Example:\n  depthgen eval --run runs/dw4 --data data/d1 --split test")]
pub struct EvalArgs {
    /// Run folder written by `depthgen train` (config.json + weights.safetensors).
    #[arg(long)]
    run: PathBuf,
    /// Dataset folder to evaluate on (the run's own or another with the same camera).
    #[arg(long)]
    data: PathBuf,
    /// Which split to evaluate.
    #[arg(long, default_value = "test", value_parser = clap::builder::PossibleValuesParser::new(["train", "val", "test"]).try_map(|s: String| parse_split(&s)))]
    split: Split,
    /// Panels (RGB, target, prediction, error) in panels-<split>.png.
    #[arg(long, default_value_t = 6)]
    panels: usize,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

fn parse_split(s: &str) -> Result<Split, String> {
    match s {
        "train" => Ok(Split::Train),
        "val" => Ok(Split::Val),
        "test" => Ok(Split::Test),
        other => Err(format!(
            "unknown split {other:?}: expected train, val or test"
        )),
    }
}

#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen ablate --data data/d1 --out runs/ablate --vary history=1,2,4,8 --epochs 5"
)]
pub struct AblateArgs {
    #[command(flatten)]
    flags: TrainFlags,
    /// Folder of the runs and of ablation.md / ablation.csv.
    #[arg(long)]
    out: PathBuf,
    /// KEY=V1,V2,...: history, stride, spacing (s), bins, lr, decoder, loss, batch, epochs. Repeat for a grid.
    #[arg(long, required = true)]
    vary: Vec<Vary>,
}

/// Every `--data` folder, loaded and joined (the first one names the run's data).
fn load_data(cfg: &TrainConfig, dirs: &[PathBuf], quiet: bool) -> anyhow::Result<TrainData> {
    let datasets = dirs
        .iter()
        .map(|dir| Ok((dir.clone(), load_dataset(cfg, dir, quiet)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(data::join(datasets)?)
}

fn load_dataset(cfg: &TrainConfig, dir: &Path, quiet: bool) -> anyhow::Result<TrainData> {
    let source = trainer::data_source(cfg, dir)?;
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new_spinner()
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} loading {pos} frames  {per_sec}")
            .expect("valid template"),
    );
    let data = data::load(dir, &source, |n| bar.inc(n))
        .with_context(|| format!("loading training data from {}", dir.display()))?;
    bar.finish_and_clear();
    Ok(data)
}

fn epoch_bar(quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} steps  {per_sec}  loss {msg}",
        )
        .expect("valid template"),
    );
    bar
}

fn on_progress(bar: &ProgressBar, label: &str, p: Progress) {
    match p {
        Progress::Epoch { epoch, steps } => {
            bar.reset();
            bar.set_length(steps);
            bar.set_prefix(format!("{label}epoch {}", epoch + 1));
        }
        Progress::Step { loss } => {
            bar.set_message(format!("{loss:.4}"));
            bar.inc(1);
        }
        Progress::EpochDone {
            epoch,
            train_loss,
            val_loss,
        } => {
            bar.println(format!(
                "{label}epoch {}: train loss {train_loss:.4}{}",
                epoch + 1,
                val_loss
                    .map(|v| format!(", val loss {v:.4}"))
                    .unwrap_or_default()
            ));
        }
    }
}

impl TrainFlags {
    /// The first `--data` folder (the run's `data_dir`) and all of them.
    fn data_dirs(&self) -> anyhow::Result<(&Path, &[PathBuf])> {
        let first = self.data.first().context("--data DIR is required")?;
        Ok((first, &self.data))
    }
}

/// The settings checked as `train` checks them, nothing trained.
pub fn check(args: &TrainArgs) -> anyhow::Result<()> {
    Ok(trainer::validate(&args.flags.config())?)
}

pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = args.flags.config();
    if args.flags.bench {
        return bench(&cfg, args.flags.gpu, &args.flags.bench_decoders);
    }
    let (data_dir, data_dirs) = args.flags.data_dirs()?;
    let out = args.out.as_deref().context("--out DIR is required")?;
    trainer::validate(&cfg)?;
    let data = load_data(&cfg, data_dirs, args.flags.quiet)?;
    let bar = epoch_bar(args.flags.quiet);
    let started = Instant::now();
    let tag = if cfg.encoder == EncoderKind::Scratch {
        "[scratch baseline] "
    } else {
        ""
    };
    let report = trainer::train(
        &cfg,
        data_dir,
        &data,
        out,
        &TrainOptions {
            resume: args.resume,
            stop_after_epochs: None,
            gpu: args.flags.gpu,
            init: args.init.clone(),
        },
        &mut |p| on_progress(&bar, tag, p),
    )
    .with_context(|| format!("training into {}", out.display()))?;
    bar.finish_and_clear();
    if !args.flags.quiet {
        let last = report.history.last();
        outln!(
            "{tag}{} epochs, {} parameters, {:.1} s; last: train loss {:.4}, val MAE {} m (constant mean {} m); {}",
            report.epochs_done,
            report.parameters,
            started.elapsed().as_secs_f64(),
            last.map_or(f64::NAN, |h| h.train_loss),
            last.and_then(|h| h.val_mae_m)
                .map_or("-".into(), |v| format!("{v:.3}")),
            last.and_then(|h| h.val_baseline_mae_m)
                .map_or("-".into(), |v| format!("{v:.3}")),
            report.run_dir.display()
        );
    }
    Ok(())
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let device = burn::tensor::Device::flex();
    let (rc, model) = trainer::load_run(&args.run, &device)
        .with_context(|| format!("loading run {}", args.run.display()))?;
    let data = load_dataset(&rc.config, &args.data, args.quiet)?;
    let (samples, ev) = trainer::evaluate(&rc, &model, &data, args.split)
        .with_context(|| format!("evaluating {}", args.run.display()))?;
    let split = format!("{:?}", args.split).to_lowercase();
    let nyu = is_nyu(&args.data);
    let name = report::model_name(&rc);
    let json = report::eval_json(&rc, (&args.run, &args.data), &split, &ev, nyu);
    let out = args.run.join(format!("eval-{split}.json"));
    depthgen_datasets::fsio::write_atomic(&out, &serde_json::to_vec_pretty(&json)?)
        .with_context(|| format!("writing {}", out.display()))?;
    let title = format!("{name} on {split} - target, predicted, abs error (m)");
    report::save_panels(
        &args.run.join(format!("panels-{split}.png")),
        &args.data,
        &data,
        &samples,
        &ev.predictions,
        args.panels,
        &title,
    )
    .context("writing panels")?;
    report::save_error_curves(&args.run, (&split, name), &data, &samples, &ev.predictions)
        .context("writing error curves")?;
    if !args.quiet {
        out!("{}", report::eval_table(name, &split, &ev, nyu));
        outln!("wrote {}", out.display());
    }
    Ok(())
}

/// True when the dataset in `dir` was imported from NYU Depth V2 (any of its layouts).
fn is_nyu(dir: &std::path::Path) -> bool {
    depthgen_datasets::Manifest::read(&dir.join("manifest.json")).is_ok_and(|m| {
        m.sequences.iter().any(|s| {
            s.record
                .import
                .as_ref()
                .is_some_and(|i| matches!(i.format.as_str(), "nyu-labeled" | "bts" | "fast-depth"))
        })
    })
}

pub fn ablate(args: &AblateArgs) -> anyhow::Result<()> {
    let cfg = args.flags.config();
    if args.flags.bench {
        bail!("--bench belongs to `depthgen train`");
    }
    if args.flags.gpu {
        bail!("--device: ablate trains on the CPU");
    }
    let (data_dir, data_dirs) = args.flags.data_dirs()?;
    trainer::validate(&cfg)?;
    ablate::check_grid(&args.vary).map_err(anyhow::Error::msg)?;
    let data = load_data(&cfg, data_dirs, args.flags.quiet)?;
    let bar = epoch_bar(args.flags.quiet);
    let rows = ablate::ablate(
        &cfg,
        &args.vary,
        data_dir,
        &data,
        &args.out,
        &mut |name, p| {
            on_progress(&bar, &format!("[{name}] "), p);
        },
    )
    .with_context(|| format!("ablation into {}", args.out.display()))?;
    bar.finish_and_clear();
    if !args.flags.quiet {
        let md = std::fs::read_to_string(args.out.join("ablation.md")).unwrap_or_default();
        out!("{md}");
        outln!(
            "{} runs; {}",
            rows.len(),
            args.out.join("ablation.csv").display()
        );
    }
    Ok(())
}

/// Median of `f`'s wall time over `n` runs after one warm-up, s.
pub(super) fn median_s(n: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[n / 2]
}

/// `depthgen train --bench [--device gpu]`: one JSON line per decoder variant (`only`: those
/// variants; empty: all three).
pub(super) fn bench(base: &TrainConfig, gpu: bool, only: &[DecoderKind]) -> anyhow::Result<()> {
    use burn::module::Module;
    use depthgen_train::model::{DepthModel, bins_tensor};
    use depthgen_train::optim::{AdamW, trainable_count};
    use depthgen_train::trainer::{LossInputs, train_step};
    let data = data::synthetic(2, 40, 384, (19, 34), 1);
    let device = trainer::training_device(gpu)?;
    let device_name = if gpu {
        "gpu (burn wgpu)"
    } else {
        "cpu (burn flex)"
    };
    let ad = device.clone().autodiff();
    let thesis = [
        (DecoderKind::Vanilla, 96.1e6, 0.0984),
        (DecoderKind::Pool, 70.6e6, 0.0318),
        (DecoderKind::Depthwise, 9.34e6, 0.0148),
    ];
    for (decoder, thesis_params, thesis_ms) in thesis {
        if !(only.is_empty() || only.contains(&decoder)) {
            continue;
        }
        let cfg = TrainConfig {
            decoder,
            ..base.clone()
        };
        let samples = data::samples(&data, Split::Train, &cfg.history_window());
        let batch = &samples[..cfg.batch.min(samples.len())];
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
        let parameters = model.as_ref().map_or(0, trainable_count);
        let mut adamw = AdamW::new(cfg.adamw);
        let mut failure = None;
        let step_s = median_s(5, || {
            // A failed step leaves `model` empty; the later repeats skip and the error is returned.
            if let Some(m) = model.take() {
                match train_step(m, &mut adamw, &data, batch, &cfg, &li, cfg.lr, &ad) {
                    Ok((m, _)) => model = Some(m),
                    Err(e) => failure = Some(e),
                }
            }
        });
        if let Some(e) = failure {
            return Err(e).context("benchmark training step");
        }
        let eval = DepthModel::new(&device, &shape).valid();
        let bins = bins_tensor(&bins_m, &device);
        let x = burn::tensor::Tensor::<4>::zeros([1, cfg.history * 384, 19, 34], &device);
        let decode_s = median_s(21, || {
            let _ = eval.forward(x.clone(), &bins).into_data();
        });
        outln!(
            "{}",
            serde_json::json!({
                "bench": "decoder", "decoder": decoder.to_string(), "device": device_name,
                "threads": std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
                "history": cfg.history, "features": [384, 19, 34], "batch": batch.len(),
                "train_samples_per_s": batch.len() as f64 / step_s, "train_step_ms": step_s * 1e3,
                "decode_ms_per_grid": decode_s * 1e3, "parameters": parameters,
                "thesis_parameters": thesis_params, "thesis_decode_ms": thesis_ms,
                "anchor": format!("benches/anchors/run.sh decoder {decoder}"),
            })
        );
    }
    Ok(())
}
