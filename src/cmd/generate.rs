use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use clap::Args;
use depthgen_gen::config::GenConfig;
use depthgen_gen::world::Family;
use depthgen_gen::{GenReport, RunOptions};
use indicatif::{ProgressBar, ProgressStyle};

/// Generate simulated flight datasets.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen gen --out data/demo\n  depthgen gen --out data/big --sequences 200 --duration 20 --threads 2 --family room,warehouse\n  depthgen gen --out data/big --sequences 200 --shard 3/16   # one job of a cluster array\n  depthgen gen --out data/s$SLURM_ARRAY_TASK_ID --sequences 200 --shard auto   # in sbatch --array=0-15\n  depthgen gen --bench            # one JSON line per resolution: frames/s and where the time goes"
)]
pub struct GenArgs {
    /// Output dataset folder (manifest.json + seq-NNNNN.mcap). Re-running resumes.
    #[arg(long, required_unless_present = "bench")]
    out: Option<PathBuf>,
    /// TOML config; flags below override its values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Number of sequences (flights), one world each [default: 4, or the config's].
    #[arg(long)]
    sequences: Option<u32>,
    /// Camera frames per sequence, >= 1 (instead of --duration).
    #[arg(long, conflicts_with = "duration", value_parser = clap::value_parser!(u32).range(1..))]
    frames: Option<u32>,
    /// Seconds of flight per sequence, (0, 3600] [default: 5].
    #[arg(long)]
    duration: Option<f64>,
    /// Dataset seed: sequence i depends only on it, i and the settings [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// World families, comma separated (corridor, room, warehouse).
    #[arg(long, value_delimiter = ',')]
    family: Option<Vec<Family>>,
    /// Image height, px [default: 544].
    #[arg(long)]
    height: Option<u32>,
    /// Image width, px [default: 960].
    #[arg(long)]
    width: Option<u32>,
    /// Sequences generated in parallel.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Generate only shard I of N (round robin over sequence indices), e.g. 0/4; `auto` reads
    /// I and N from a cluster engine's array (Slurm, Kubernetes Indexed Jobs, AWS / Google
    /// Cloud Batch).
    #[arg(long, value_parser = super::shard::parse_shard)]
    shard: Option<super::shard::ShardArg>,
    /// --shard auto: the number of tasks, where the engine does not say it (Kubernetes,
    /// AWS Batch); checked against the engine's where it does.
    #[arg(long, requires = "shard")]
    shards: Option<u32>,
    /// Replace what a rerun would otherwise refuse: sequences made with other settings are
    /// regenerated, sequences beyond --sequences removed.
    #[arg(long)]
    force: bool,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
    /// Measure frames/s at 544x960 and 272x480 and print one JSON line each.
    #[arg(long)]
    bench: bool,
}

fn config_from(args: &GenArgs) -> anyhow::Result<GenConfig> {
    let mut cfg = match &args.config {
        Some(path) => GenConfig::from_toml_file(path)?,
        None => GenConfig::default(),
    };
    if let Some(v) = args.sequences {
        cfg.sequences = v;
    }
    if let Some(v) = args.frames {
        cfg.frames = v;
    }
    if let Some(v) = args.duration {
        cfg.frames = 0;
        cfg.duration_s = v;
    }
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = &args.family {
        cfg.world.families.clone_from(v);
    }
    if let Some(v) = args.height {
        cfg.camera.height = v;
    }
    if let Some(v) = args.width {
        cfg.camera.width = v;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// A frame-counting progress bar (hidden when `quiet`).
pub(super) fn progress_bar(total: u64, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames  {per_sec}  ETA {eta}",
        )
        .expect("the template is valid"),
    );
    bar
}

/// The settings checked as `run` checks them, nothing generated.
pub fn check(args: &GenArgs) -> anyhow::Result<()> {
    config_from(args).map(|_| ())
}

pub fn run(args: GenArgs) -> anyhow::Result<()> {
    let cfg = config_from(&args)?;
    if args.bench {
        return bench(&cfg, args.threads);
    }
    let out = args.out.as_deref().context("--out is required")?;
    let shard = super::shard::resolve_shard(args.shard, args.shards)?;
    let total = u64::from(cfg.frames_per_sequence())
        * (0..cfg.sequences)
            .filter(|&i| shard.is_none_or(|s| s.contains(i)))
            .count() as u64;
    let bar = progress_bar(total, args.quiet);
    let tick = bar.clone();
    let run = RunOptions {
        threads: args.threads,
        shard,
        force: args.force,
        progress: Arc::new(move |n| tick.inc(n)),
    };
    let report = depthgen_gen::generate(&cfg, out, &run)
        .with_context(|| format!("generating into {}", out.display()))?;
    bar.finish_and_clear();
    if !args.quiet {
        print_summary(&report, out)?;
    }
    Ok(())
}

fn print_summary(report: &GenReport, out: &Path) -> anyhow::Result<()> {
    let m = &report.manifest;
    let frames: u64 = m.sequences.iter().map(|s| u64::from(s.record.frames)).sum();
    let bytes: u64 = m.sequences.iter().map(|s| s.bytes).sum();
    let contacts = m
        .sequences
        .iter()
        .filter(|s| s.record.ended_by_contact)
        .count();
    outln!(
        "{} sequences ({} generated, {} kept), {frames} frames, {:.1} MB ({:.0} kB/frame), {contacts} ended by contact, {:.1} s",
        m.sequences.len(),
        report.generated,
        report.reused,
        bytes as f64 / 1e6,
        bytes as f64 / frames.max(1) as f64 / 1e3,
        report.wall_s
    );
    outln!("manifest: {}", report.manifest_path.display());
    outln!(
        "open any {}/seq-*.mcap in Foxglove (https://app.foxglove.dev, Open local file): image panel on /camera/image, 3D panel on /tf",
        out.display()
    );
    Ok(())
}

pub(super) fn bench(base: &GenConfig, threads: usize) -> anyhow::Result<()> {
    for (height, width) in [(544, 960), (272, 480)] {
        let mut cfg = base.clone();
        cfg.camera.height = height;
        cfg.camera.width = width;
        // One world of each family, 120 frames each: the first seed whose three sequences draw
        // corridor, room and warehouse.
        cfg.sequences = 3;
        cfg.frames = 120;
        cfg.seed = (base.seed..base.seed + 1000)
            .find(|&seed| {
                let mut c = cfg.clone();
                c.seed = seed;
                let mut families: Vec<_> = (0..3)
                    .filter_map(|i| depthgen_gen::sequence::SequencePlan::new(&c, i).ok())
                    .map(|p| p.world.family)
                    .collect();
                families.sort_by_key(|f| f.name());
                families.dedup();
                families.len() == 3
            })
            .unwrap_or(base.seed);
        let dir = tempfile::tempdir().context("creating a temporary folder")?;
        let run = RunOptions {
            threads,
            ..RunOptions::default()
        };
        let cpu_before = super::bench::process_cpu_s();
        let r = depthgen_gen::generate(&cfg, dir.path(), &run)?;
        let cpu_s = super::bench::process_cpu_s_since(cpu_before);
        let t = &r.times;
        let frames = t.frames.max(1) as f64;
        let ms = |s: f64| (s / frames * 1e3 * 1000.0).round() / 1000.0;
        let line = serde_json::json!({
            "bench": "gen",
            "resolution": format!("{height}x{width}"),
            "threads": threads,
            "sequences": r.manifest.sequences.iter().map(|s| s.record.family.clone()).collect::<Vec<_>>(),
            "frames": t.frames,
            "wall_s": (r.wall_s * 1000.0).round() / 1000.0,
            "frames_per_s": (frames / r.wall_s * 10.0).round() / 10.0,
            "render_ms_per_frame": ms(t.render_s),
            "physics_ms_per_frame": ms(t.physics_s),
            "png_ms_per_frame": ms(t.encode_s),
            "write_ms_per_frame": ms(t.write_s),
            "bytes_per_frame": (t.bytes as f64 / frames).round(),
            // CPU of the whole process (render threads too), to set beside the anchor's: on a
            // machine the renderer already fills, the ratio is bounded by theirs.
            "cpu_ms_per_frame": cpu_s.map(ms),
            "cores_busy": cpu_s.map(|s| (s / r.wall_s * 100.0).round() / 100.0),
            "depth_storage": cfg.output.depth,
            "anchor": format!(
                "benches/anchors/run.sh render {height} {width} {}",
                (0..cfg.sequences)
                    .map(|i| format!("{}:{i}", cfg.seed))
                    .collect::<Vec<_>>()
                    .join(" ")
            ),
        });
        outln!("{line}");
    }
    Ok(())
}
