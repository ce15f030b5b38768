//! `depthgen recipe FILE --out DIR`: the whole learned-perception recipe of issue #32 as one
//! resumable command: gen -> (features) -> train -> rounds of (fly the model on tuning worlds
//! with `--record`, fine-tune on everything recorded so far) -> eval -> export. Each step is a
//! depthgen subcommand run in this process; a finished step leaves `DIR/steps/NAME.json`, so a
//! killed recipe resumes at the step it was in (training with `--resume`), and ends with the
//! same weights as an uninterrupted one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context as _, bail};
use clap::{Args, Parser as _};
use depthgen_datasets::fsio::write_atomic;
use serde::{Deserialize, Serialize};

/// Runs a recipe (TOML, every key documented in `recipes/`) into one folder.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen recipe recipes/forest-scratch.toml --out recipes-out/scratch --threads 2\n  depthgen recipe recipes/forest-dav2s.toml --out recipes-out/dav2s --encoder-weights model.safetensors\n\nOutputs: DIR/data (generated set), DIR/rounds/K/{flights,data,tuning} (recorded flights of round K),\nDIR/runs/rK (each round's model), DIR/run (the final model), DIR/bundle (its export),\nDIR/report.md and DIR/report.json (each round's tuning-world success, eval metrics, step times)."
)]
pub struct RecipeArgs {
    /// The recipe (TOML; unknown keys are errors).
    file: PathBuf,
    /// Output folder; rerun the same command to resume.
    #[arg(long)]
    out: PathBuf,
    /// Moves every world of the recipe (generated data, recorded and tuning worlds); < 1000000.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads for generation and flights (the result does not depend on it).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Depth-Anything-S weights (safetensors) for recipes with `encoder = "cached"`.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// No progress bars from the steps.
    #[arg(long)]
    quiet: bool,
    /// Stop after this many steps of this call (tests interrupt a recipe with it).
    #[arg(long, hide = true)]
    stop_after: Option<usize>,
    /// Run the steps up to and including this one (by its name in DIR/steps/; finished ones are
    /// skipped), then stop: what `depthgen slurm recipe` submits as one job per step.
    #[arg(long, value_name = "NAME")]
    step: Option<String>,
    /// Record step NAME as finished from the output already in place (what `depthgen slurm
    /// recipe --tasks N` does after merging a flying step's array), without running it.
    #[arg(long, value_name = "NAME", hide = true, conflicts_with = "step")]
    adopt_step: Option<String>,
}

impl RecipeArgs {
    /// The output folder.
    pub fn out(&self) -> &Path {
        &self.out
    }
}

/// A step of a recipe run as the Slurm executor sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepStatus {
    pub name: String,
    /// The depthgen command the step runs (gen, train, fly, eval, export, ...).
    pub command: String,
    /// Its arguments, the command first (as the recipe runs it, before `--quiet`).
    pub argv: Vec<String>,
    /// Finished: its record is there and its output is the file it wrote.
    pub done: bool,
}

/// Every step of the recipe `args` runs, in order, with whether it has finished.
pub fn step_status(args: &RecipeArgs) -> anyhow::Result<Vec<StepStatus>> {
    let recipe = Recipe::read(&args.file)?;
    let mut steps = plan(&recipe, args)?;
    let steps_dir = args.out.join("steps");
    Ok(steps
        .iter_mut()
        .map(|step| {
            join_negative_values(&mut step.argv);
            StepStatus {
                name: step.name.clone(),
                command: step.argv[0].clone(),
                argv: step.argv.clone(),
                done: step_done(step, &steps_dir).is_some(),
            }
        })
        .collect())
}

/// The record of `step` when it finished and its output is still what it wrote.
fn step_done(step: &Step, steps_dir: &Path) -> Option<StepRecord> {
    let bytes = std::fs::read(steps_dir.join(format!("{}.json", step.name))).ok()?;
    let record = serde_json::from_slice::<StepRecord>(&bytes).ok()?;
    (record.argv == step.argv
        && output_fingerprint(&step.output).is_ok_and(|h| h == record.output_sha256))
    .then_some(record)
}

/// A recipe file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub data: DataStep,
    pub train: TrainStep,
    #[serde(default)]
    pub features: Option<FeaturesStep>,
    pub rounds: Rounds,
    pub tuning: Tuning,
}

/// `[data]`: the generated training set (`depthgen gen`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataStep {
    pub sequences: u32,
    pub duration_s: f64,
    pub width: u32,
    pub height: u32,
    pub family: String,
}

/// `[train]`: the first model and, with `rounds.epochs`, every fine-tune (`depthgen train`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainStep {
    /// `scratch` (trained end to end on RGB) or `cached` (Depth-Anything features).
    pub encoder: String,
    #[serde(default)]
    pub scratch_features: Option<String>,
    pub epochs: u32,
    #[serde(default)]
    pub max_train_samples: Option<u32>,
    /// The share of each subset drawn from near windows (`train --near-share`; optional).
    #[serde(default)]
    pub near_share: Option<f64>,
    /// Seconds between the history's frames (`train --history-spacing`; optional: 1 frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub history_spacing_s: Option<f64>,
    /// The history's frames encoded together (`train --fuse-history`, scratch only; optional).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fuse_history: bool,
    /// The scratch encoder's output channels (`train --scratch-channels`; optional: 64).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scratch_channels: Option<u32>,
    pub batch: u32,
    pub loss: String,
    pub lr: f64,
    /// `cpu`, or `gpu` for a binary built with `--features wgpu`.
    #[serde(default = "cpu")]
    pub device: String,
}

fn cpu() -> String {
    "cpu".into()
}

/// `[features]`: the encoder cache for `encoder = "cached"` (`depthgen features`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesStep {
    /// Encoder input HxW (multiples of 14).
    pub input: String,
    /// Attention heads, for weights other than the standard ViT-S (6); optional.
    #[serde(default)]
    pub heads: Option<u32>,
}

/// `[rounds]`: DAgger rounds on tuning worlds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rounds {
    pub count: u32,
    /// Tuning worlds flown and recorded per round.
    pub worlds: u32,
    /// Fine-tune epochs per round.
    pub epochs: u32,
    pub spacing_m: f64,
    pub speed_mps: f64,
    /// Windows per epoch of the fine-tunes (optional: `train.max_train_samples`).
    #[serde(default)]
    pub max_train_samples: Option<u32>,
    /// Windows per epoch of the last round's fine-tune, the one that makes `DIR/run` (optional:
    /// `max_train_samples`): the last round has the most data to learn from.
    #[serde(default)]
    pub final_max_train_samples: Option<u32>,
    /// Denser flights recorded beside each round's from `from_round` on (optional).
    #[serde(default)]
    pub dense: Option<Dense>,
}

/// `[rounds.dense]`: extra recorded flights at a denser spacing, on their own tuning worlds
/// (round k: `(k + 1) * 1000000 + 500000 + seed`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dense {
    pub spacing_m: f64,
    pub worlds: u32,
    pub from_round: u32,
}

/// `[tuning]`: the tuning worlds every round's model flies for the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tuning {
    pub worlds: u32,
}

/// Largest recipe file read (they are a few KB): `recipe /dev/zero` must not read forever.
const MAX_RECIPE_BYTES: u64 = 1 << 20;

fn read_bounded(path: &Path) -> anyhow::Result<String> {
    use std::io::Read as _;
    let mut text = String::new();
    std::fs::File::open(path)?
        .take(MAX_RECIPE_BYTES + 1)
        .read_to_string(&mut text)?;
    if text.len() as u64 > MAX_RECIPE_BYTES {
        bail!("larger than {MAX_RECIPE_BYTES} bytes: not a recipe");
    }
    Ok(text)
}

impl Recipe {
    /// Reads and range-checks a recipe; errors name the file and the key.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text =
            read_bounded(path).with_context(|| format!("reading recipe {}", path.display()))?;
        let recipe: Recipe =
            toml::from_str(&text).with_context(|| format!("recipe {}", path.display()))?;
        recipe
            .validate()
            .with_context(|| format!("recipe {}", path.display()))?;
        Ok(recipe)
    }

    fn validate(&self) -> anyhow::Result<()> {
        self.validate_data_and_train()?;
        self.validate_rounds()?;
        check(
            (1..=10_000).contains(&self.tuning.worlds),
            "tuning.worlds",
            "1..=10000",
        )
    }

    /// `[data]`, `[train]` and whether `[features]` is there when the encoder needs it.
    fn validate_data_and_train(&self) -> anyhow::Result<()> {
        let (d, t) = (&self.data, &self.train);
        check(
            (1..=10_000).contains(&d.sequences),
            "data.sequences",
            "1..=10000",
        )?;
        check(
            d.duration_s > 0.0 && d.duration_s <= 600.0,
            "data.duration_s",
            "(0, 600] s",
        )?;
        check(
            ["scratch", "cached"].contains(&t.encoder.as_str()),
            "train.encoder",
            "scratch or cached",
        )?;
        check(
            !t.fuse_history || t.encoder == "scratch",
            "train.fuse_history",
            "encoder = \"scratch\" (cached features come one frame at a time)",
        )?;
        check(
            t.scratch_channels.is_none_or(|c| {
                t.encoder == "scratch" && depthgen_train::model::scratch_channels_ok(c as usize)
            }),
            "train.scratch_channels",
            "a multiple of 4 in 16..=512, with encoder = \"scratch\"",
        )?;
        check(
            t.encoder != "cached" || self.features.is_some(),
            "features",
            "a [features] section for encoder = \"cached\"",
        )?;
        check((1..=1000).contains(&t.epochs), "train.epochs", "1..=1000")?;
        check(
            t.near_share.is_none_or(|f| (0.0..=1.0).contains(&f)),
            "train.near_share",
            "0..=1",
        )?;
        check(
            t.history_spacing_s
                .is_none_or(|v| v > 0.0 && v <= depthgen_train::trainer::MAX_HISTORY_SPACING_S),
            "train.history_spacing_s",
            "(0, 2] s",
        )
    }

    /// `[rounds]` and its optional `[rounds.dense]`.
    fn validate_rounds(&self) -> anyhow::Result<()> {
        let r = &self.rounds;
        check((0..=100).contains(&r.count), "rounds.count", "0..=100")?;
        check(
            (1..=10_000).contains(&r.worlds),
            "rounds.worlds",
            "1..=10000",
        )?;
        check((1..=1000).contains(&r.epochs), "rounds.epochs", "1..=1000")?;
        for (n, key) in [
            (r.max_train_samples, "rounds.max_train_samples"),
            (r.final_max_train_samples, "rounds.final_max_train_samples"),
        ] {
            if let Some(n) = n {
                check((1..=10_000_000).contains(&n), key, "1..=10000000")?;
            }
        }
        let Some(dense) = &r.dense else {
            return Ok(());
        };
        check(
            dense.spacing_m.is_finite() && (1.0..=20.0).contains(&dense.spacing_m),
            "rounds.dense.spacing_m",
            "1..=20 m",
        )?;
        check(
            (1..=10_000).contains(&dense.worlds),
            "rounds.dense.worlds",
            "1..=10000",
        )?;
        check(
            dense.from_round >= 1 && dense.from_round <= r.count,
            "rounds.dense.from_round",
            "1..=rounds.count",
        )
    }
}

/// `Ok` when `ok`, else the error "KEY: expected EXPECTED" that names the recipe's key.
fn check(ok: bool, key: &str, expected: &str) -> anyhow::Result<()> {
    if ok {
        Ok(())
    } else {
        bail!("{key}: expected {expected}")
    }
}

/// One step: a depthgen command line, and the file that proves it finished.
#[derive(Debug, Clone)]
struct Step {
    name: String,
    argv: Vec<String>,
    output: PathBuf,
    /// A training step resumes its run folder when a checkpoint is there.
    run_dir: Option<PathBuf>,
}

/// What a finished step leaves in `DIR/steps/`: with its output's hash, so a rerun skips it
/// only while the output is the file the step wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StepRecord {
    name: String,
    argv: Vec<String>,
    seconds: f64,
    output_sha256: String,
}

/// `DIR/recipe.json`: marks DIR as a recipe's folder (a rerun resumes in it; any other non-empty
/// folder is refused) and records what made it.
const RECIPE_MARK: &str = "recipe.json";

/// The recipe's worlds for `seed`: round k records on `(k + 1) * 1000000 + seed`, the tuning
/// flights on `1000000 + seed`; the evaluation worlds (seed 0 ..) are never flown.
fn round_seed(seed: u64, round: u32) -> u64 {
    depthgen_gen::fly::recording::TUNING_SEED_MIN * (u64::from(round) + 1) + seed
}

/// Round k's denser recorded flights: half-way between round k's and round k + 1's seeds.
fn dense_seed(seed: u64, round: u32) -> u64 {
    round_seed(seed, round) + depthgen_gen::fly::recording::TUNING_SEED_MIN / 2
}

fn tuning_seed(seed: u64) -> u64 {
    depthgen_gen::fly::recording::TUNING_SEED_MIN + seed
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Every step of `recipe` into `out`, in order.
fn plan(recipe: &Recipe, args: &RecipeArgs) -> anyhow::Result<Vec<Step>> {
    let out = &args.out;
    let data = out.join("data");
    let mut steps = vec![gen_step(recipe, args, &data)];
    steps.extend(features_step(recipe, args, &data, "features-data")?);
    let mut datasets = vec![data.clone()];
    let mut model = run_dir(out, recipe, 0);
    steps.push(train_step(
        recipe,
        &datasets,
        &model,
        None,
        recipe.train.epochs,
    ));
    for k in 1..=recipe.rounds.count {
        let round = out.join("rounds").join(k.to_string());
        let recorded = round.join("data");
        let perception = flown_model(recipe, args, &model, &round, &mut steps);
        steps.push(tuning_step(
            recipe,
            args,
            &perception,
            &round.join("tuning"),
            k,
        ));
        let rec = Recording::round(recipe, args, &round, k);
        steps.push(record_step(recipe, args, &perception, &rec, &recorded));
        steps.extend(features_step(
            recipe,
            args,
            &recorded,
            &format!("features-round-{k}"),
        )?);
        datasets.push(recorded);
        if let Some(dense) = recipe.rounds.dense.as_ref().filter(|d| k >= d.from_round) {
            let recorded = round.join("dense-data");
            let rec = Recording::dense(args, &round, k, dense);
            steps.push(record_step(recipe, args, &perception, &rec, &recorded));
            steps.extend(features_step(
                recipe,
                args,
                &recorded,
                &format!("features-dense-{k}"),
            )?);
            datasets.push(recorded);
        }
        let next = run_dir(out, recipe, k);
        let mut fine_tune =
            train_step(recipe, &datasets, &next, Some(&model), recipe.rounds.epochs);
        let last = recipe
            .rounds
            .final_max_train_samples
            .filter(|_| k == recipe.rounds.count);
        if let Some(n) = last.or(recipe.rounds.max_train_samples) {
            set_flag(&mut fine_tune.argv, "--max-train-samples", &n.to_string());
        }
        steps.push(fine_tune);
        model = next;
    }
    let last = out.join("rounds").join("final");
    let perception = flown_model(recipe, args, &model, &last, &mut steps);
    steps.push(tuning_step(
        recipe,
        args,
        &perception,
        &last.join("tuning"),
        recipe.rounds.count + 1,
    ));
    steps.push(eval_step(&model, &data));
    steps.push(export_step(
        recipe,
        args,
        &model,
        &out.join("bundle"),
        "export",
    ));
    Ok(steps)
}

/// The model folder of round `k`: `runs/rK`, the last one `DIR/run`.
fn run_dir(out: &Path, recipe: &Recipe, k: u32) -> PathBuf {
    if k == recipe.rounds.count {
        out.join("run")
    } else {
        out.join("runs").join(format!("r{k}"))
    }
}

fn gen_step(recipe: &Recipe, args: &RecipeArgs, data: &Path) -> Step {
    let d = &recipe.data;
    let argv = [
        "gen",
        "--out",
        &s(data),
        "--sequences",
        &d.sequences.to_string(),
        "--duration",
        &d.duration_s.to_string(),
        "--width",
        &d.width.to_string(),
        "--height",
        &d.height.to_string(),
        "--family",
        &d.family,
        "--seed",
        &args.seed.to_string(),
        "--threads",
        &args.threads.to_string(),
    ];
    Step {
        name: "gen".into(),
        argv: argv.iter().map(ToString::to_string).collect(),
        output: data.join("manifest.json"),
        run_dir: None,
    }
}

/// `features` for a cached-encoder recipe (nothing for scratch).
fn features_step(
    recipe: &Recipe,
    args: &RecipeArgs,
    data: &Path,
    name: &str,
) -> anyhow::Result<Option<Step>> {
    let Some(f) = recipe
        .features
        .as_ref()
        .filter(|_| recipe.train.encoder == "cached")
    else {
        return Ok(None);
    };
    let weights = args
        .encoder_weights
        .as_ref()
        .context("this recipe trains on Depth-Anything features: give --encoder-weights")?;
    let mut argv = vec![
        "features".into(),
        s(data),
        "--encoder-weights".into(),
        s(weights),
        "--input".into(),
        f.input.clone(),
    ];
    if let Some(heads) = f.heads {
        argv.extend(["--heads".into(), heads.to_string()]);
    }
    Ok(Some(Step {
        name: name.into(),
        argv,
        output: data.join("features"),
        run_dir: None,
    }))
}

fn train_step(
    recipe: &Recipe,
    datasets: &[PathBuf],
    run: &Path,
    init: Option<&Path>,
    epochs: u32,
) -> Step {
    let t = &recipe.train;
    let mut argv: Vec<String> = vec!["train".into()];
    for d in datasets {
        argv.extend(["--data".into(), s(d)]);
    }
    argv.extend([
        "--out".into(),
        s(run),
        "--encoder".into(),
        t.encoder.clone(),
    ]);
    if let Some(hw) = &t.scratch_features {
        argv.extend(["--scratch-features".into(), hw.clone()]);
    }
    argv.extend([
        "--epochs".into(),
        epochs.to_string(),
        "--batch".into(),
        t.batch.to_string(),
        "--loss".into(),
        t.loss.clone(),
        "--lr".into(),
        t.lr.to_string(),
        "--device".into(),
        t.device.clone(),
    ]);
    if let Some(n) = t.max_train_samples {
        argv.extend(["--max-train-samples".into(), n.to_string()]);
    }
    if let Some(share) = t.near_share {
        argv.extend(["--near-share".into(), share.to_string()]);
    }
    if let Some(spacing) = t.history_spacing_s {
        argv.extend(["--history-spacing".into(), spacing.to_string()]);
    }
    if t.fuse_history {
        argv.push("--fuse-history".into());
    }
    if let Some(c) = t.scratch_channels {
        argv.extend(["--scratch-channels".into(), c.to_string()]);
    }
    if let Some(init) = init {
        argv.extend(["--init".into(), s(init)]);
    }
    Step {
        name: format!(
            "train-{}",
            run.file_name()
                .map_or("run".into(), |n| n.to_string_lossy().into_owned())
        ),
        argv,
        output: run.join("weights.safetensors"),
        run_dir: Some(run.to_path_buf()),
    }
}

/// What flies a model: its run folder (scratch), or its bundle (cached: tract runs the
/// Depth-Anything encoder), exported by a step added here.
fn flown_model(
    recipe: &Recipe,
    args: &RecipeArgs,
    model: &Path,
    round: &Path,
    steps: &mut Vec<Step>,
) -> String {
    if recipe.train.encoder == "scratch" {
        return format!("run:{}", s(model));
    }
    let bundle = round.join("bundle");
    let name = format!(
        "export-{}",
        round
            .file_name()
            .map_or("round".into(), |n| n.to_string_lossy().into_owned())
    );
    steps.push(export_step(recipe, args, model, &bundle, &name));
    format!("run:{}", s(&bundle))
}

/// The flights' settings: the camera of the generated data (recorded frames train beside it).
fn fly_config(recipe: &Recipe) -> serde_json::Value {
    let mut cfg = depthgen_gen::fly::FlyConfig::default();
    cfg.camera.width = recipe.data.width;
    cfg.camera.height = recipe.data.height;
    serde_json::to_value(cfg).expect("the fly config serialises")
}

fn fly_argv(
    recipe: &Recipe,
    args: &RecipeArgs,
    perception: &str,
    out: &Path,
    seed: u64,
    worlds: u32,
) -> Vec<String> {
    let r = &recipe.rounds;
    let config = s(&args.out.join("fly.json"));
    [
        "fly",
        "--out",
        &s(out),
        "--config",
        &config,
        "--worlds",
        &worlds.to_string(),
        "--seed",
        &seed.to_string(),
        "--spacing",
        &r.spacing_m.to_string(),
        "--speed",
        &r.speed_mps.to_string(),
        "--perception",
        perception,
        "--threads",
        &args.threads.to_string(),
        "--no-mcap",
    ]
    .iter()
    .map(ToString::to_string)
    .collect()
}

/// The model of round `k - 1` on the tuning worlds, for the report.
fn tuning_step(recipe: &Recipe, args: &RecipeArgs, perception: &str, out: &Path, k: u32) -> Step {
    Step {
        name: format!("tuning-{}", k - 1),
        argv: fly_argv(
            recipe,
            args,
            perception,
            out,
            tuning_seed(args.seed),
            recipe.tuning.worlds,
        ),
        output: out.join("summary.json"),
        run_dir: None,
    }
}

/// One set of recorded flights of a round: its step name, flights folder, worlds and spacing.
struct Recording {
    name: String,
    flights: PathBuf,
    seed: u64,
    worlds: u32,
    /// Another spacing than `rounds.spacing_m` (the dense flights).
    spacing_m: Option<f64>,
}

impl Recording {
    /// Round `k`'s flights on its own tuning worlds.
    fn round(recipe: &Recipe, args: &RecipeArgs, round: &Path, k: u32) -> Self {
        Self {
            name: format!("record-round-{k}"),
            flights: round.join("flights"),
            seed: round_seed(args.seed, k),
            worlds: recipe.rounds.worlds,
            spacing_m: None,
        }
    }

    /// Round `k`'s denser flights (`[rounds.dense]`).
    fn dense(args: &RecipeArgs, round: &Path, k: u32, dense: &Dense) -> Self {
        Self {
            name: format!("record-dense-{k}"),
            flights: round.join("dense-flights"),
            seed: dense_seed(args.seed, k),
            worlds: dense.worlds,
            spacing_m: Some(dense.spacing_m),
        }
    }
}

/// The current model's flights of `rec`, recorded into `recorded`.
fn record_step(
    recipe: &Recipe,
    args: &RecipeArgs,
    perception: &str,
    rec: &Recording,
    recorded: &Path,
) -> Step {
    let mut argv = fly_argv(recipe, args, perception, &rec.flights, rec.seed, rec.worlds);
    if let Some(spacing) = rec.spacing_m {
        set_flag(&mut argv, "--spacing", &spacing.to_string());
    }
    argv.extend(["--record".into(), s(recorded)]);
    Step {
        name: rec.name.clone(),
        argv,
        output: recorded.join("manifest.json"),
        run_dir: None,
    }
}

/// Sets `flag`'s value in `argv` (replacing it where present, appending otherwise).
fn set_flag(argv: &mut Vec<String>, flag: &str, value: &str) {
    match argv.iter().position(|a| a == flag) {
        Some(i) if i + 1 < argv.len() => argv[i + 1] = value.to_string(),
        _ => argv.extend([flag.to_string(), value.to_string()]),
    }
}

fn eval_step(run: &Path, data: &Path) -> Step {
    Step {
        name: "eval".into(),
        argv: [
            "eval",
            "--run",
            &s(run),
            "--data",
            &s(data),
            "--split",
            "test",
        ]
        .iter()
        .map(ToString::to_string)
        .collect(),
        output: run.join("eval-test.json"),
        run_dir: None,
    }
}

fn export_step(recipe: &Recipe, args: &RecipeArgs, run: &Path, bundle: &Path, name: &str) -> Step {
    let mut argv: Vec<String> = vec![
        "export".into(),
        "--run".into(),
        s(run),
        "--out".into(),
        s(bundle),
    ];
    if let Some(w) = &args.encoder_weights
        && recipe.train.encoder == "cached"
    {
        argv.extend(["--encoder-weights".into(), s(w)]);
        if let Some(heads) = recipe.features.as_ref().and_then(|f| f.heads) {
            argv.extend(["--heads".into(), heads.to_string()]);
        }
    }
    Step {
        name: name.into(),
        argv,
        output: bundle.join("manifest.json"),
        run_dir: None,
    }
}

/// Runs one step in this process unless `DIR/steps/NAME.json` says it finished.
fn run_step(step: &Step, steps_dir: &Path, quiet: bool) -> anyhow::Result<StepRecord> {
    let record_path = steps_dir.join(format!("{}.json", step.name));
    if let Some(record) = step_done(step, steps_dir) {
        return Ok(record);
    }
    let mut argv = vec!["depthgen".to_string()];
    argv.extend(step.argv.iter().cloned());
    if step
        .run_dir
        .as_ref()
        .is_some_and(|d| d.join("checkpoint.safetensors").exists())
    {
        argv.push("--resume".into());
    }
    // `export` has no progress to hide.
    if quiet && step.argv[0] != "export" {
        argv.push("--quiet".into());
    }
    let started = Instant::now();
    let cli = super::Cli::try_parse_from(&argv)
        .with_context(|| format!("step {}: {}", step.name, argv.join(" ")))?;
    super::run(cli).map_err(|e| step_failed(step, &argv, e))?;
    if !step.output.exists() {
        bail!(
            "step {}: finished without {}",
            step.name,
            step.output.display()
        );
    }
    let record = StepRecord {
        name: step.name.clone(),
        argv: step.argv.clone(),
        seconds: started.elapsed().as_secs_f64(),
        output_sha256: output_fingerprint(&step.output)?,
    };
    write_atomic(&record_path, &serde_json::to_vec_pretty(&record)?)?;
    Ok(record)
}

/// Records `step` as finished from its output, made elsewhere (a merged Slurm array): the
/// record a run of the step would leave, so later runs skip it while the output stays.
fn adopt_step(step: &Step, steps_dir: &Path) -> anyhow::Result<()> {
    if !step.output.exists() {
        bail!(
            "--adopt-step {}: {} is not there",
            step.name,
            step.output.display()
        );
    }
    let record = StepRecord {
        name: step.name.clone(),
        argv: step.argv.clone(),
        seconds: 0.0,
        output_sha256: output_fingerprint(&step.output)?,
    };
    let path = steps_dir.join(format!("{}.json", step.name));
    write_atomic(&path, &serde_json::to_vec_pretty(&record)?)?;
    Ok(())
}

/// What a step's output is checked by before the step is skipped: a file's SHA-256; for a
/// folder (the features cache) the SHA-256 of its listing (names and sizes, sorted), which a
/// truncated or missing file changes without re-reading gigabytes of features.
fn output_fingerprint(path: &Path) -> anyhow::Result<String> {
    if !path.is_dir() {
        return Ok(depthgen_datasets::fsio::sha256_file(path)?);
    }
    let mut listing: Vec<String> = std::fs::read_dir(path)
        .with_context(|| format!("reading {}", path.display()))?
        .flatten()
        .map(|e| {
            let size = e.metadata().map_or(0, |m| m.len());
            format!("{}\t{size}", e.file_name().to_string_lossy())
        })
        .collect();
    listing.sort();
    Ok(depthgen_datasets::fsio::sha256_hex(
        listing.join("\n").as_bytes(),
    ))
}

/// A step's error in the recipe's terms: the step's own message names the step command's flags
/// (`--resume`, `--force`), which the recipe passes itself or does not have.
fn step_failed(step: &Step, argv: &[String], e: anyhow::Error) -> anyhow::Error {
    let folder = step.output.parent().map_or_else(
        || step.output.display().to_string(),
        |p| p.display().to_string(),
    );
    anyhow::anyhow!(
        "step {} ({}) stopped: {e:#}\n(in a recipe: the recipe resumes training by itself and has no --force; remove {folder} to redo this step, or run the recipe into a new --out)",
        step.name,
        argv.join(" ")
    )
}

/// DIR, created and locked for the whole run, and its own: empty, new, or marked by an earlier
/// run of a recipe ([`RECIPE_MARK`]); the mark is (re)written with this run's recipe and seed.
fn claim_out(
    args: &RecipeArgs,
    recipe: &Recipe,
) -> anyhow::Result<depthgen_datasets::fsio::FolderLock> {
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating --out {}", out.display()))?;
    let lock = depthgen_datasets::fsio::FolderLock::acquire(out)
        .with_context(|| format!("--out {}", out.display()))?;
    let mark = out.join(RECIPE_MARK);
    let marked = std::fs::read(&mark)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|v| v["recorded_by"] == "depthgen recipe");
    if !marked {
        let foreign = std::fs::read_dir(out)
            .with_context(|| format!("reading --out {}", out.display()))?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .find(|n| n != depthgen_datasets::fsio::LOCK_FILE);
        if let Some(name) = foreign {
            bail!(
                "--out {}: holds {name} and is not a recipe's folder (no {RECIPE_MARK}): choose an empty or new folder",
                out.display()
            );
        }
    }
    let record = serde_json::json!({
        "recorded_by": "depthgen recipe",
        "recipe": args.file.display().to_string(),
        "recipe_settings": recipe,
        "seed": args.seed,
        "version": env!("CARGO_PKG_VERSION"),
    });
    write_atomic(&mark, &serde_json::to_vec_pretty(&record)?)?;
    Ok(lock)
}

/// Every step's command line parsed and checked by its command's own validation before the
/// first step runs: a bad value is named with its step, not found after gen and train ran.
/// `fly_json` is the recipe's fly config, written where the steps expect it only once DIR is
/// claimed: the check reads a temporary copy (`staged`) instead.
fn check_steps(steps: &[Step], fly_json: &Path, staged: &Path) -> anyhow::Result<()> {
    let (real, staged) = (s(fly_json), s(staged));
    for step in steps {
        let argv = std::iter::once("depthgen".to_string()).chain(step.argv.iter().map(|a| {
            if *a == real {
                staged.clone()
            } else {
                a.clone()
            }
        }));
        let cli = super::Cli::try_parse_from(argv)
            .map_err(|e| anyhow::anyhow!("step {}: {}", step.name, e.to_string().trim_end()))?;
        super::check(&cli).with_context(|| format!("step {}", step.name))?;
    }
    Ok(())
}

/// `--flag value` pairs whose value starts with '-' joined as `--flag=value`: a negative number
/// reaches the step's own range check instead of being read as a flag.
fn join_negative_values(argv: &mut Vec<String>) {
    let mut out = Vec::with_capacity(argv.len());
    let mut words = std::mem::take(argv).into_iter().peekable();
    while let Some(w) = words.next() {
        match words.peek() {
            Some(v)
                if w.starts_with("--")
                    && !w.contains('=')
                    && v.starts_with('-')
                    && v.parse::<f64>().is_ok() =>
            {
                let v = words.next().unwrap_or_default();
                out.push(format!("{w}={v}"));
            }
            _ => out.push(w),
        }
    }
    *argv = out;
}

pub fn run(args: &RecipeArgs) -> anyhow::Result<()> {
    let recipe = Recipe::read(&args.file)?;
    if !(1..=64).contains(&args.threads) {
        bail!("--threads {}: expected 1..=64", args.threads);
    }
    if recipe.train.encoder == "scratch" && args.encoder_weights.is_some() {
        bail!(
            "--encoder-weights: the recipe trains the scratch baseline (train.encoder = \"scratch\"), which reads no encoder weights"
        );
    }
    if args.seed >= depthgen_gen::fly::recording::TUNING_SEED_MIN {
        bail!(
            "--seed {}: expected below 1000000 (the recipe's tuning worlds are 1000000 + seed and up)",
            args.seed
        );
    }
    let mut steps = plan(&recipe, args)?;
    for step in &mut steps {
        join_negative_values(&mut step.argv);
    }
    let fly_json = serde_json::to_vec_pretty(&fly_config(&recipe))?;
    let staged = tempfile::NamedTempFile::new().context("a temporary fly config")?;
    std::fs::write(staged.path(), &fly_json).context("a temporary fly config")?;
    check_steps(&steps, &args.out.join("fly.json"), staged.path())?;
    let _lock = claim_out(args, &recipe)?;
    let steps_dir = args.out.join("steps");
    std::fs::create_dir_all(&steps_dir)
        .with_context(|| format!("creating {}", steps_dir.display()))?;
    write_atomic(&args.out.join("fly.json"), &fly_json)?;
    if let Some(name) = &args.adopt_step {
        let Some(step) = steps.iter().find(|s| &s.name == name) else {
            bail!("--adopt-step {name}: not a step of this recipe");
        };
        return adopt_step(step, &steps_dir);
    }
    let until = match &args.step {
        Some(name) => match steps.iter().position(|s| &s.name == name) {
            Some(i) => Some(i + 1),
            None => {
                let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
                bail!("--step {name}: not a step of this recipe (its steps: {names:?})");
            }
        },
        None => args.stop_after,
    };
    let mut done = Vec::new();
    for (i, step) in steps.iter().enumerate() {
        if until.is_some_and(|n| i >= n) {
            return Ok(());
        }
        if !args.quiet {
            eprintln!("[{}/{}] {}", i + 1, steps.len(), step.name);
        }
        done.push(run_step(step, &steps_dir, args.quiet)?);
    }
    let report = report(&recipe, args, &steps, &done)?;
    write_atomic(
        &args.out.join("report.json"),
        &serde_json::to_vec_pretty(&report)?,
    )?;
    let md = report_md(&report);
    write_atomic(&args.out.join("report.md"), md.as_bytes())?;
    if !args.quiet {
        outln!("{md}");
    }
    Ok(())
}

/// `report.json`: the recipe, each round's tuning-world results, eval metrics, step times.
fn report(
    recipe: &Recipe,
    args: &RecipeArgs,
    steps: &[Step],
    done: &[StepRecord],
) -> anyhow::Result<serde_json::Value> {
    let read = |p: &Path| -> anyhow::Result<serde_json::Value> {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", p.display()))
    };
    let mut rounds = Vec::new();
    for step in steps.iter().filter(|s| s.name.starts_with("tuning-")) {
        let summary = read(&step.output)?;
        let mode = &summary["modes"][0];
        rounds.push(serde_json::json!({
            "round": step.name.trim_start_matches("tuning-").parse::<u32>().unwrap_or(0),
            "perception": mode["perception"],
            "success": mode["success"],
            "collision": mode["collision"],
            "timeout": mode["timeout"],
            "missed_rate": mode["learned_grid_vs_oracle"]["missed_rate"],
            "phantom_rate": mode["learned_grid_vs_oracle"]["phantom_rate"],
            "worlds": summary["worlds"],
            "seed": summary["seed"],
        }));
    }
    let eval = steps
        .iter()
        .find(|s| s.name == "eval")
        .map(|s| read(&s.output))
        .transpose()?;
    Ok(serde_json::json!({
        "recipe": recipe,
        "seed": args.seed,
        "tuning_seed": tuning_seed(args.seed),
        "rounds": rounds,
        "eval_test": eval.map(|e| serde_json::json!({
            "mae_m": e["metrics"]["mae_m"],
            "constant_mean_mae_m": e["constant_mean_baseline"]["mae_m"],
            "risk": e["metrics"]["risk"],
        })),
        "steps": done,
        "versions": {"depthgen": env!("CARGO_PKG_VERSION")},
    }))
}

fn report_md(report: &serde_json::Value) -> String {
    let mut md = format!(
        "# depthgen recipe (seed {}; tuning worlds seed {})\n\n| round | success | collision | timeout | missed | phantom |\n|---|---|---|---|---|---|\n",
        report["seed"], report["tuning_seed"]
    );
    let pct = |v: &serde_json::Value| {
        v.as_f64()
            .map_or("-".into(), |x| format!("{:.1}%", 100.0 * x))
    };
    let count = |v: &serde_json::Value| format!("{} ({})", v["count"], pct(&v["rate"]));
    for r in report["rounds"].as_array().into_iter().flatten() {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            r["round"],
            count(&r["success"]),
            count(&r["collision"]),
            count(&r["timeout"]),
            pct(&r["missed_rate"]),
            pct(&r["phantom_rate"])
        ));
    }
    if let Some(e) = report["eval_test"].as_object() {
        md.push_str(&format!(
            "\nTest split: MAE {:.3} m (constant mean {:.3} m).\n",
            e["mae_m"].as_f64().unwrap_or(f64::NAN),
            e["constant_mean_mae_m"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    md.push_str("\n| step | seconds |\n|---|---|\n");
    for s in report["steps"].as_array().into_iter().flatten() {
        md.push_str(&format!(
            "| {} | {:.1} |\n",
            s["name"].as_str().unwrap_or("?"),
            s["seconds"].as_f64().unwrap_or(0.0)
        ));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped scratch recipe with two rounds and the given dense flights and window count.
    fn recipe_with(dense: Option<Dense>, max_train_samples: Option<u32>) -> Recipe {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/recipes/forest-scratch.toml"
        ))
        .unwrap();
        let mut r: Recipe = toml::from_str(&text).unwrap();
        r.validate().unwrap();
        r.rounds.count = 2;
        r.rounds.dense = dense;
        r.rounds.max_train_samples = max_train_samples;
        r
    }

    fn args(seed: u64) -> RecipeArgs {
        RecipeArgs {
            file: "r.toml".into(),
            out: "out".into(),
            seed,
            threads: 1,
            encoder_weights: None,
            quiet: true,
            stop_after: None,
            step: None,
            adopt_step: None,
        }
    }

    fn value<'a>(argv: &'a [String], flag: &str) -> &'a str {
        let i = argv.iter().position(|a| a == flag).unwrap();
        &argv[i + 1]
    }

    #[test]
    fn dense_rounds_record_beside_the_round_on_their_own_worlds() {
        let plain = plan(&recipe_with(None, None), &args(7)).unwrap();
        assert!(plain.iter().all(|s| !s.name.starts_with("record-dense")));
        let dense = Dense {
            spacing_m: 2.5,
            worlds: 5,
            from_round: 2,
        };
        let recipe = recipe_with(Some(dense), Some(2500));
        let steps = plan(&recipe, &args(7)).unwrap();
        let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
        assert!(
            !names.contains(&"record-dense-1") && names.contains(&"record-dense-2"),
            "{names:?}"
        );
        let d = steps.iter().find(|s| s.name == "record-dense-2").unwrap();
        assert_eq!(value(&d.argv, "--spacing"), "2.5");
        assert_eq!(value(&d.argv, "--worlds"), "5");
        // Round 2 records on 3000007; its dense flights on 3500007, neither a round's nor the
        // tuning worlds' (1000007).
        assert_eq!(value(&d.argv, "--seed"), "3500007");
        let seeds: Vec<&str> = steps
            .iter()
            .filter(|s| s.argv[0] == "fly")
            .map(|s| value(&s.argv, "--seed"))
            .collect();
        assert_eq!(
            seeds.iter().filter(|s| **s == "3500007").count(),
            1,
            "{seeds:?}"
        );
        // The last fine-tune trains on the dense flights too, with the rounds' window count.
        let last = steps.iter().rfind(|s| s.argv[0] == "train").unwrap();
        assert!(
            last.argv.iter().any(|a| a.ends_with("rounds/2/dense-data")),
            "{:?}",
            last.argv
        );
        assert_eq!(value(&last.argv, "--max-train-samples"), "2500");
        let first = steps.iter().find(|s| s.argv[0] == "train").unwrap();
        assert_eq!(
            value(&first.argv, "--max-train-samples"),
            "1500",
            "round 0 keeps train's"
        );
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/recipes/forest-scratch.toml"
        ))
        .unwrap()
        .replace("spacing_m = 2.5 ", "spacing_m = 0.5 ");
        let r: Recipe = toml::from_str(&text).unwrap();
        assert!(
            r.validate()
                .unwrap_err()
                .to_string()
                .contains("rounds.dense.spacing_m")
        );
    }

    #[test]
    fn the_final_window_count_applies_to_the_last_fine_tune_only() {
        let mut recipe = recipe_with(None, Some(1200));
        recipe.rounds.final_max_train_samples = Some(2500);
        let steps = plan(&recipe, &args(7)).unwrap();
        let windows: Vec<&str> = steps
            .iter()
            .filter(|s| s.argv[0] == "train")
            .map(|s| value(&s.argv, "--max-train-samples"))
            .collect();
        assert_eq!(windows, ["1500", "1200", "2500"]);
        recipe.rounds.final_max_train_samples = Some(0);
        let err = recipe.validate().unwrap_err().to_string();
        assert!(err.contains("rounds.final_max_train_samples"), "{err}");
    }

    #[test]
    fn the_near_share_reaches_every_training_step_and_is_range_checked() {
        let mut recipe = recipe_with(None, None);
        let steps = plan(&recipe, &args(7)).unwrap();
        assert!(
            steps
                .iter()
                .all(|s| !s.argv.contains(&"--near-share".to_string()))
        );
        recipe.train.near_share = Some(0.3);
        let steps = plan(&recipe, &args(7)).unwrap();
        let shares: Vec<&str> = steps
            .iter()
            .filter(|s| s.argv[0] == "train")
            .map(|s| value(&s.argv, "--near-share"))
            .collect();
        assert_eq!(shares, ["0.3", "0.3", "0.3"]);
        recipe.train.near_share = Some(1.5);
        let err = recipe.validate().unwrap_err().to_string();
        assert!(err.contains("train.near_share"), "{err}");
    }

    #[test]
    fn the_history_spacing_reaches_every_training_step_and_is_range_checked() {
        let mut recipe = recipe_with(None, None);
        recipe.train.history_spacing_s = None;
        let steps = plan(&recipe, &args(7)).unwrap();
        assert!(
            steps
                .iter()
                .all(|s| !s.argv.contains(&"--history-spacing".to_string()))
        );
        recipe.train.history_spacing_s = Some(0.2);
        let steps = plan(&recipe, &args(7)).unwrap();
        let spacings: Vec<&str> = steps
            .iter()
            .filter(|s| s.argv[0] == "train")
            .map(|s| value(&s.argv, "--history-spacing"))
            .collect();
        assert_eq!(spacings, ["0.2", "0.2", "0.2"]);
        for bad in [0.0, -0.1, 2.5, f64::NAN] {
            recipe.train.history_spacing_s = Some(bad);
            let err = recipe.validate().unwrap_err().to_string();
            assert!(err.contains("train.history_spacing_s"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_fused_history_reaches_every_training_step_with_the_scratch_encoder_only() {
        let mut recipe = recipe_with(None, None);
        recipe.train.fuse_history = false;
        let steps = plan(&recipe, &args(7)).unwrap();
        assert!(
            steps
                .iter()
                .all(|s| !s.argv.contains(&"--fuse-history".to_string()))
        );
        recipe.train.fuse_history = true;
        let steps = plan(&recipe, &args(7)).unwrap();
        let trains: Vec<_> = steps.iter().filter(|s| s.argv[0] == "train").collect();
        assert_eq!(trains.len(), 3);
        assert!(
            trains
                .iter()
                .all(|s| s.argv.contains(&"--fuse-history".to_string()))
        );
        recipe.train.encoder = "cached".into();
        let err = recipe.validate().unwrap_err().to_string();
        assert!(err.contains("train.fuse_history"), "{err}");
    }

    #[test]
    fn the_scratch_width_reaches_every_training_step_and_is_range_checked() {
        let mut recipe = recipe_with(None, None);
        let steps = plan(&recipe, &args(7)).unwrap();
        assert!(
            steps
                .iter()
                .all(|s| !s.argv.contains(&"--scratch-channels".to_string()))
        );
        recipe.train.scratch_channels = Some(128);
        let steps = plan(&recipe, &args(7)).unwrap();
        let widths: Vec<&str> = steps
            .iter()
            .filter(|s| s.argv[0] == "train")
            .map(|s| value(&s.argv, "--scratch-channels"))
            .collect();
        assert_eq!(widths, ["128", "128", "128"]);
        for bad in [0, 10, 130, 1024] {
            recipe.train.scratch_channels = Some(bad);
            let err = recipe.validate().unwrap_err().to_string();
            assert!(err.contains("train.scratch_channels"), "{bad}: {err}");
        }
        recipe.train.scratch_channels = Some(128);
        recipe.train.fuse_history = false;
        recipe.train.encoder = "cached".into();
        let err = recipe.validate().unwrap_err().to_string();
        assert!(err.contains("train.scratch_channels"), "{err}");
    }
}
