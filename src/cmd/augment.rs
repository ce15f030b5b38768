use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand, ValueEnum};
use depthgen_augment::{Policy, RgbImage, ops};
use depthgen_datasets::WriterOptions;
use depthgen_datasets::expand::{Draw, ExpandOptions, expand};
use depthgen_datasets::image::{PngLevel, decode_png_rgb, encode_png_rgb};
use indicatif::{ProgressBar, ProgressStyle};

/// Augment images (torchvision semantics) or expand a dataset with augmented copies.
#[derive(Debug, Args)]
#[command(
    args_conflicts_with_subcommands = true,
    after_help = "Examples:\n  depthgen augment out/demo --out out/demo-aug              # originals + one copy per op (5x)\n  depthgen augment out/demo --out out/aug --ops blur,jitter --copies 2 --seed 7\n  depthgen augment apply in.png out.png --op hue --factor 0.1"
)]
pub struct AugmentArgs {
    #[command(subcommand)]
    command: Option<AugmentCommand>,
    /// Dataset folder to expand.
    dir: Option<PathBuf>,
    /// Output dataset folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Ops: blur, erase, jitter, gray (thesis parameters).
    #[arg(long, value_delimiter = ',', default_value = "blur,erase,jitter,gray")]
    ops: Vec<String>,
    /// Augmented copies per op and sequence.
    #[arg(long, default_value_t = 1)]
    copies: u32,
    /// Seed of the augmentation parameters (the same seed gives the same bytes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Draw parameters per frame (thesis) or once per sequence.
    #[arg(long, value_enum, default_value_t = DrawArg::Frame)]
    draw: DrawArg,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DrawArg {
    Frame,
    Sequence,
}

#[derive(Debug, Subcommand)]
enum AugmentCommand {
    /// Apply one op with explicit parameters to a PNG (for conformance checks).
    #[command(
        after_help = "Examples:\n  depthgen augment apply in.png out.png --op gaussian-blur --kernel 3 --sigma 1.2\n  depthgen augment apply in.png out.png --op erase --top 10 --left 20 --height 8 --width 6 --value 0\n  depthgen augment apply in.png out.png --op brightness --factor 1.2"
    )]
    Apply(ApplyArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OpArg {
    GaussianBlur,
    Erase,
    Brightness,
    Contrast,
    Saturation,
    Hue,
    Grayscale,
}

#[derive(Debug, Args)]
struct ApplyArgs {
    /// Input image: an 8-bit RGB PNG.
    input: PathBuf,
    /// Output PNG (8-bit RGB), written atomically.
    output: PathBuf,
    /// The torchvision op to apply.
    #[arg(long, value_enum)]
    op: OpArg,
    /// brightness / contrast / saturation factor (>= 0) or hue shift in [-0.5, 0.5].
    #[arg(long, allow_negative_numbers = true)]
    factor: Option<f64>,
    /// gaussian-blur kernel size, px (odd, >= 1).
    #[arg(long)]
    kernel: Option<usize>,
    /// gaussian-blur standard deviation, px (> 0).
    #[arg(long)]
    sigma: Option<f64>,
    /// erase: first row of the region, px.
    #[arg(long)]
    top: Option<u32>,
    /// erase: first column of the region, px.
    #[arg(long)]
    left: Option<u32>,
    /// erase: region height, px.
    #[arg(long)]
    height: Option<u32>,
    /// erase: region width, px.
    #[arg(long)]
    width: Option<u32>,
    /// erase: fill value of every channel, 0..=255 [default: 0].
    #[arg(long)]
    value: Option<f64>,
}

fn need<T>(v: Option<T>, flag: &str, op: &str) -> anyhow::Result<T> {
    v.with_context(|| format!("--op {op} needs {flag}"))
}

fn read_png(path: &Path) -> anyhow::Result<RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (w, h, data) = decode_png_rgb(&bytes)
        .with_context(|| format!("{}: expected an 8-bit RGB PNG", path.display()))?;
    Ok(RgbImage::new(w, h, data)?)
}

fn apply(a: &ApplyArgs) -> anyhow::Result<()> {
    let img = read_png(&a.input)?;
    let out = match a.op {
        OpArg::GaussianBlur => ops::gaussian_blur(
            &img,
            need(a.kernel, "--kernel", "gaussian-blur")?,
            need(a.sigma, "--sigma", "gaussian-blur")?,
        )?,
        OpArg::Erase => ops::erase(
            &img,
            need(a.top, "--top", "erase")?,
            need(a.left, "--left", "erase")?,
            need(a.height, "--height", "erase")?,
            need(a.width, "--width", "erase")?,
            [a.value.unwrap_or(0.0); 3],
        )?,
        OpArg::Brightness => {
            ops::adjust_brightness(&img, need(a.factor, "--factor", "brightness")?)?
        }
        OpArg::Contrast => ops::adjust_contrast(&img, need(a.factor, "--factor", "contrast")?)?,
        OpArg::Saturation => {
            ops::adjust_saturation(&img, need(a.factor, "--factor", "saturation")?)?
        }
        OpArg::Hue => ops::adjust_hue(&img, need(a.factor, "--factor", "hue")?)?,
        OpArg::Grayscale => ops::rgb_to_grayscale(&img),
    };
    let mut png = Vec::new();
    encode_png_rgb(
        &out.data,
        out.width,
        out.height,
        PngLevel::Balanced,
        &mut png,
    )?;
    depthgen_datasets::fsio::write_atomic(&a.output, &png)?;
    Ok(())
}

pub fn run(args: &AugmentArgs) -> anyhow::Result<()> {
    if let Some(AugmentCommand::Apply(a)) = &args.command {
        return apply(a);
    }
    let (Some(dir), Some(out)) = (&args.dir, &args.out) else {
        bail!("give a dataset folder and --out (or use `depthgen augment apply`)");
    };
    let policies = args
        .ops
        .iter()
        .map(|name| {
            Policy::by_name(name).with_context(|| {
                format!("--ops: unknown op '{name}' (expected blur, erase, jitter, gray)")
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {pos} frames  {per_sec}")
            .expect("valid template"),
    );
    let tick = bar.clone();
    let opts = ExpandOptions {
        policies,
        copies: args.copies,
        seed: args.seed,
        draw: match args.draw {
            DrawArg::Frame => Draw::PerFrame,
            DrawArg::Sequence => Draw::PerSequence,
        },
        png: PngLevel::Fast,
        writer: WriterOptions::default(),
        progress: Box::new(move |n| tick.inc(n)),
    };
    let manifest = expand(dir, out, &opts)
        .with_context(|| format!("augmenting {} into {}", dir.display(), out.display()))?;
    bar.finish_and_clear();
    if !args.quiet {
        outln!(
            "{} sequences in {}",
            manifest.sequences.len(),
            out.join("manifest.json").display()
        );
    }
    Ok(())
}
