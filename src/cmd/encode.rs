use std::path::PathBuf;

use anyhow::Context as _;
use candle_core::Device;
use clap::{Args, ValueEnum};
use depthgen_datasets::image::decode_png_rgb;
use depthgen_train::features::{FeatureOptions, Layers, Precision, build_cache};
use depthgen_train::preprocess::preprocess;
use depthgen_train::{Compute, Encoder, EncoderConfig, Ops, PosInterp, Version};
use indicatif::{ProgressBar, ProgressStyle};

/// Depth-Anything release (`--version`), shared by encode, features and export.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum VersionArg {
    V1,
    V2,
}

impl From<VersionArg> for Version {
    fn from(v: VersionArg) -> Self {
        match v {
            VersionArg::V1 => Version::V1,
            VersionArg::V2 => Version::V2,
        }
    }
}

/// Position-embedding interpolation (`--pos-interp`), shared by encode, features and export.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum InterpArg {
    Official,
    Transformers,
}

impl From<InterpArg> for PosInterp {
    fn from(v: InterpArg) -> Self {
        match v {
            InterpArg::Official => PosInterp::Official,
            InterpArg::Transformers => PosInterp::Transformers,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DeviceArg {
    Cpu,
    Cuda,
}

/// Encoder settings shared by `encode` and `features`.
#[derive(Debug, Args)]
pub struct EncoderArgs {
    /// Depth-Anything checkpoint (.pth or .safetensors; official `pretrained.*` or transformers
    /// `backbone.*` names), or a Hugging Face model id ORG/NAME[:FILE] found in the local HF cache
    /// (downloaded into it where a network exists), e.g. depth-anything/Depth-Anything-V2-Small.
    #[arg(long)]
    encoder_weights: PathBuf,
    /// Encoder input HxW, multiples of 14.
    #[arg(long, default_value = "266x476", value_parser = parse_size)]
    input: (usize, usize),
    /// Depth-Anything release of the weights (decides the intermediate blocks taken).
    #[arg(long, value_enum, default_value_t = VersionArg::V2)]
    version: VersionArg,
    /// How the position embeddings are interpolated to the input size.
    #[arg(long, value_enum, default_value_t = InterpArg::Official)]
    pos_interp: InterpArg,
    /// Attention heads (default: width / 64, 6 for ViT-S).
    #[arg(long)]
    heads: Option<usize>,
    /// Where the encoder runs: cpu, or cuda (a binary built with --features cuda).
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    device: DeviceArg,
    /// Arithmetic of the matrix products [default: f16 on cuda, f32 on cpu]. f16 runs them as
    /// PyTorch autocast (residual stream, LayerNorm and softmax stay f32); on the CPU it takes
    /// candle's slower path.
    #[arg(long, value_enum)]
    compute: Option<ComputeArg>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ComputeArg {
    F32,
    F16,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s.split_once('x').ok_or("expected HxW, e.g. 266x476")?;
    let h: usize = h
        .parse()
        .map_err(|_| format!("height '{h}' is not a number"))?;
    let w: usize = w
        .parse()
        .map_err(|_| format!("width '{w}' is not a number"))?;
    if h == 0 || w == 0 || !h.is_multiple_of(14) || !w.is_multiple_of(14) {
        return Err(format!(
            "{h}x{w}: both sides must be positive multiples of 14"
        ));
    }
    Ok((h, w))
}

impl EncoderArgs {
    fn config(&self) -> EncoderConfig {
        EncoderConfig {
            version: self.version.into(),
            pos_interp: self.pos_interp.into(),
            heads: self.heads,
        }
    }

    /// The weights file: the path given, or the model id resolved through the HF cache.
    fn weights(&self) -> anyhow::Result<PathBuf> {
        Ok(depthgen_train::weights::resolve(&self.encoder_weights)?)
    }

    fn compute(&self) -> Compute {
        match (self.compute, self.device) {
            (Some(ComputeArg::F32), _) | (None, DeviceArg::Cpu) => Compute::F32,
            (Some(ComputeArg::F16), _) | (None, DeviceArg::Cuda) => Compute::F16,
        }
    }

    fn load(&self, device: &Device) -> anyhow::Result<Encoder> {
        let ops = Ops::for_device(device, self.compute());
        Ok(Encoder::load_with_ops(
            &self.weights()?,
            self.config(),
            device,
            ops,
        )?)
    }

    fn device(&self) -> anyhow::Result<Device> {
        match self.device {
            DeviceArg::Cpu => Ok(Device::Cpu),
            DeviceArg::Cuda => Device::new_cuda(0)
                .context("--device cuda: build with `--features cuda` on a machine with CUDA"),
        }
    }
}

/// Encode one image: the four intermediate layers as safetensors (`layer0`..`layer3`).
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen encode frame.png --encoder-weights depth_anything_v2_vits.pth --out frame.safetensors"
)]
pub struct EncodeArgs {
    /// Input image: an 8-bit RGB PNG (any size; resized to --input).
    image: PathBuf,
    #[command(flatten)]
    encoder: EncoderArgs,
    /// Output safetensors file with the four intermediate layers (layer0..layer3).
    #[arg(long)]
    out: PathBuf,
}

pub fn encode(args: &EncodeArgs) -> anyhow::Result<()> {
    let device = args.encoder.device()?;
    let encoder = args.encoder.load(&device)?;
    let bytes =
        std::fs::read(&args.image).with_context(|| format!("reading {}", args.image.display()))?;
    let (w, h, rgb) = decode_png_rgb(&bytes)
        .with_context(|| format!("{}: expected an 8-bit RGB PNG", args.image.display()))?;
    let x = preprocess(&rgb, (h as usize, w as usize), args.encoder.input, &device)?;
    let layers = encoder.forward(&x)?;
    let named: std::collections::HashMap<String, candle_core::Tensor> = layers
        .into_iter()
        .enumerate()
        .map(|(i, t)| (format!("layer{i}"), t))
        .collect();
    let bytes = safetensors::serialize(&named, None)
        .with_context(|| format!("serialising {}", args.out.display()))?;
    depthgen_datasets::fsio::write_atomic(&args.out, &bytes)
        .with_context(|| format!("writing {}", args.out.display()))?;
    outln!(
        "wrote {} (4 layers of {}x{}x{})",
        args.out.display(),
        encoder.dim(),
        args.encoder.input.0 / 14,
        args.encoder.input.1 / 14
    );
    Ok(())
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LayersArg {
    Last,
    All,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DtypeArg {
    F16,
    F32,
}

/// Cache encoder features of a dataset: DIR/features/<encoder-id>/seq-NNNNN.safetensors.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen features data/d1 --encoder-weights depth_anything_v2_vits.pth --batch 4"
)]
pub struct FeaturesArgs {
    /// Dataset folder (manifest.json + seq-*.mcap); the cache goes to DIR/features/<id>/.
    dir: PathBuf,
    #[command(flatten)]
    encoder: EncoderArgs,
    /// Which intermediate layers to cache: the last (what the decoder reads) or all four.
    #[arg(long, value_enum, default_value_t = LayersArg::Last)]
    layers: LayersArg,
    /// Storage type of the cached features (f16 halves the size).
    #[arg(long, value_enum, default_value_t = DtypeArg::F16)]
    dtype: DtypeArg,
    /// Frames per encoder forward pass.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Only shard I of N (round robin over sequence indices).
    #[arg(long, value_parser = parse_shard)]
    shard: Option<(u32, u32)>,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

fn parse_shard(s: &str) -> Result<(u32, u32), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N")?;
    let (i, n): (u32, u32) = (
        i.parse().map_err(|_| "bad shard index")?,
        n.parse().map_err(|_| "bad shard count")?,
    );
    if n == 0 || i >= n {
        return Err(format!("expected I < N, got {i}/{n}"));
    }
    Ok((i, n))
}

pub fn features(args: &FeaturesArgs) -> anyhow::Result<()> {
    let device = args.encoder.device()?;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {pos} images  {per_sec}")
            .expect("valid template"),
    );
    let tick = bar.clone();
    let opts = FeatureOptions {
        input: args.encoder.input,
        layers: match args.layers {
            LayersArg::Last => Layers::Last,
            LayersArg::All => Layers::All,
        },
        precision: match args.dtype {
            DtypeArg::F16 => Precision::F16,
            DtypeArg::F32 => Precision::F32,
        },
        compute: args.encoder.compute(),
        batch: args.batch,
        shard: args.shard,
        progress: Box::new(move |n| tick.inc(n)),
    };
    let report = build_cache(
        &args.dir,
        &args.encoder.weights()?,
        args.encoder.config(),
        &opts,
        &device,
    )
    .with_context(|| format!("caching features of {}", args.dir.display()))?;
    bar.finish_and_clear();
    if !args.quiet {
        outln!(
            "{} written, {} kept, in {}",
            report.written,
            report.kept,
            report.dir.display()
        );
    }
    Ok(())
}
