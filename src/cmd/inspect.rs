use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use depthgen_gen::inspect::{InspectOptions, inspect};

/// Draw a dataset: frames with labels beside their depth, histograms, world maps.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen inspect out/demo --out out/demo-pictures\n  depthgen inspect out/demo --seq 2 --frames 100..110 --out pics"
)]
pub struct InspectArgs {
    /// Dataset folder (with manifest.json).
    dir: PathBuf,
    /// Only these sequences (repeatable).
    #[arg(long = "seq")]
    sequences: Vec<u32>,
    /// Frame range A..B (end exclusive); default: a few evenly spaced frames.
    #[arg(long, value_parser = parse_range)]
    frames: Option<(usize, usize)>,
    /// Frames per sequence when --frames is not given.
    #[arg(long, default_value_t = 4)]
    per_sequence: usize,
    /// Folder for the PNGs.
    #[arg(long)]
    out: PathBuf,
}

fn parse_range(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s.split_once("..").ok_or("expected A..B, e.g. 10..20")?;
    let a: usize = a
        .parse()
        .map_err(|_| format!("'{a}' is not a frame index"))?;
    let b: usize = b
        .parse()
        .map_err(|_| format!("'{b}' is not a frame index"))?;
    if b <= a {
        return Err(format!("empty range {a}..{b}"));
    }
    Ok((a, b))
}

pub fn run(args: &InspectArgs) -> anyhow::Result<()> {
    let opts = InspectOptions {
        sequences: args.sequences.clone(),
        frames: args.frames,
        frames_per_sequence: args.per_sequence,
    };
    let written = inspect(&args.dir, &args.out, &opts)
        .with_context(|| format!("inspecting {}", args.dir.display()))?;
    outln!("wrote {} pictures to {}", written.len(), args.out.display());
    Ok(())
}
