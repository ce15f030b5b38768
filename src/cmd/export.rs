use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand, ValueEnum};
use depthgen_datasets::Manifest;
use depthgen_datasets::image::decode_png_rgb;
use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_export::bundle::{
    EncoderInputChoice, EncoderSource, ExportRequest, VerifyOptions, verify_bundle, write_bundle,
};
use depthgen_train::EncoderConfig;

use super::encode::{InterpArg, VersionArg};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum InputArg {
    /// float32 (1, H, W, 3) pixel values 0..255 at the camera size; resize + normalisation in the graph.
    Camera,
    /// float32 (1, 3, h, w) at the encoder size, normalised by the caller.
    Normalized,
}

/// Export a trained run for the drone: ONNX graphs (TensorRT 8.5 op set), test case, engine
/// build script, manifest with hashes.
#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
    depthgen export --run runs/dw --encoder-weights depth_anything_v2_vits.pth --out bundle\n  \
    depthgen export --run runs/scratch --out bundle-scratch\n  \
    depthgen bundle verify bundle")]
pub struct ExportArgs {
    /// The trained run (config.json + weights.safetensors).
    #[arg(long)]
    run: PathBuf,
    /// The bundle folder to create (must not exist, or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Depth-Anything checkpoint the run's features were made with (cached-encoder runs), or a
    /// Hugging Face model id found in the local HF cache.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// Depth-Anything release of the weights (decides the feature block).
    #[arg(long, value_enum, default_value_t = VersionArg::V2)]
    version: VersionArg,
    /// How the position embeddings are interpolated to the input size (as the features were made).
    #[arg(long, value_enum, default_value_t = InterpArg::Official)]
    pos_interp: InterpArg,
    /// Attention heads (default: width / 64, 6 for ViT-S).
    #[arg(long)]
    heads: Option<usize>,
    /// What encoder.onnx takes.
    #[arg(long, value_enum, default_value_t = InputArg::Camera)]
    encoder_input: InputArg,
    /// The dataset whose camera and collision model the bundle records [default: the run's].
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// The drone camera's frame rate, Hz: a run trained with `--history-spacing` takes its
    /// history stride in frames from it (30: the flights' camera).
    #[arg(long, default_value_t = 30.0)]
    camera_hz: f64,
    /// The test frame (PNG at the camera size) [default: the middle frame of the dataset's
    /// first test sequence].
    #[arg(long)]
    frame: Option<PathBuf>,
    /// NMPC config (JSON, as `nmpc sim --config`) recorded for cfmpc [default: the shipped one].
    #[arg(long)]
    nmpc_config: Option<PathBuf>,
    /// Also build the TensorRT engines here (needs trtexec on PATH, i.e. TensorRT installed).
    #[arg(long)]
    engine: bool,
    /// A cfmpc built for the Jetson (aarch64-unknown-linux-gnu, glibc <= 2.31; `make bundle`
    /// builds it) to include beside the host's.
    #[arg(long)]
    cfmpc_aarch64: Option<PathBuf>,
    /// cfmpc's source tree as a tar (Cargo.lock + vendored crates; `make bundle` makes it with
    /// scripts/vendor_cfmpc.py) to include, so it builds offline on the Jetson.
    #[arg(long)]
    cfmpc_source: Option<PathBuf>,
    /// Sign the bundle's manifest with this secret key (from `depthgen bundle keygen`; minisign
    /// format), into manifest.json.minisig: `bundle verify --key` on the drone checks it.
    #[arg(long, value_name = "KEY")]
    sign: Option<PathBuf>,
}

/// Deployment bundles.
#[derive(Debug, Args)]
#[command(after_help = "Example:\n  depthgen bundle verify bundle")]
pub struct BundleArgs {
    #[command(subcommand)]
    command: BundleCommand,
}

#[derive(Debug, Subcommand)]
enum BundleCommand {
    /// Check a bundle: every file's hash, and both graphs run in tract on the test case give the
    /// recorded outputs.
    #[command(after_help = "Example:\n  depthgen bundle verify bundle")]
    Verify {
        /// The bundle folder.
        bundle: PathBuf,
        /// Also start each cfmpc build this machine can run (qemu-aarch64 for the Jetson's) and
        /// ask it for its versions: a program from the bundle runs, killed after 10 s.
        #[arg(long)]
        probe_cfmpc: bool,
        /// The public key (from `bundle keygen`) the bundle must be signed with.
        #[arg(long, value_name = "PUB")]
        key: Option<PathBuf>,
    },
    /// Make a key pair for signed bundles: DIR/depthgen.key (secret, mode 0600: keep it on the
    /// workstation) and DIR/depthgen.pub (copy it to the drone).
    #[command(
        after_help = "Example:\n  depthgen bundle keygen --out ~/.depthgen\n  depthgen export --run runs/r3 --out bundle --sign ~/.depthgen/depthgen.key\n  depthgen bundle verify bundle --key depthgen.pub"
    )]
    Keygen {
        /// Folder for the two key files (existing keys are never replaced).
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the bundle's graphs in tract on a folder of frames (PNG, sorted by name) with the
    /// ring of the last H frames; one JSON line per frame: {"frame", "grid"} (m, row-major).
    /// What the bundle's perception.py must reproduce on the Jetson.
    #[command(after_help = "Example:\n  depthgen bundle run bundle --frames frames/ > grids.jsonl")]
    Run {
        /// The bundle folder.
        bundle: PathBuf,
        /// A folder of RGB PNG frames at the camera size.
        #[arg(long)]
        frames: PathBuf,
    },
}

/// PNG files of a folder, sorted by name.
fn png_frames(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut frames: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("--frames {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
        .collect();
    frames.sort();
    if frames.is_empty() {
        bail!("--frames {}: no PNG files", dir.display());
    }
    Ok(frames)
}

fn run_bundle(bundle: &Path, frames: &Path) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut perception = depthgen_export::perception::BundlePerception::load(bundle)?;
    let mut stdout = std::io::stdout().lock();
    for path in png_frames(frames)? {
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let (w, h, rgb) = decode_png_rgb(&bytes)
            .with_context(|| format!("{}: not an RGB PNG", path.display()))?;
        let camera = &perception.manifest().camera;
        if (w, h) != (camera.width, camera.height) {
            bail!(
                "{}: a {w}x{h} frame, the bundle's camera is {}x{} (frames are not resized)",
                path.display(),
                camera.width,
                camera.height
            );
        }
        let grid = perception
            .grid(&rgb, w as usize, h as usize)
            .with_context(|| format!("{}", path.display()))?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
        let line = serde_json::json!({ "frame": name, "grid": grid });
        if writeln!(stdout, "{line}").is_err() {
            // A closed stdout (a pipe into head) ends the run quietly.
            return Ok(());
        }
    }
    Ok(())
}

fn run_config(run: &Path) -> anyhow::Result<depthgen_train::trainer::RunConfig> {
    let path = run.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("--run {}: reading {}", run.display(), path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a run config", path.display()))
}

/// RGB bytes, width, height.
type RgbFrame = (Vec<u8>, u32, u32);

/// The dataset's manifest and the test frame: the middle frame of the first test sequence (or
/// the first sequence when there is no test split).
fn dataset_frame(dir: &Path) -> anyhow::Result<(Manifest, Option<RgbFrame>)> {
    let manifest_path = dir.join("manifest.json");
    let manifest = Manifest::read(&manifest_path)
        .with_context(|| format!("dataset {}: reading its manifest", dir.display()))?;
    let entry = manifest
        .splits
        .test
        .first()
        .and_then(|i| manifest.sequences.iter().find(|s| s.record.index == *i))
        .or_else(|| manifest.sequences.first());
    let frame = match entry {
        None => None,
        Some(e) => {
            let path = dir.join(&e.file);
            let mut reader = e.open_verified(dir)?;
            let n = reader.len();
            if n == 0 {
                None
            } else {
                let f = reader
                    .frame(n / 2)
                    .with_context(|| format!("reading {}", path.display()))?;
                Some((f.rgb, f.width, f.height))
            }
        }
    };
    Ok((manifest, frame))
}

pub fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let run = run_config(&args.run)?;
    let data_dir = args
        .dataset
        .clone()
        .unwrap_or_else(|| PathBuf::from(&run.data_dir));
    let (manifest, dataset_frame) = dataset_frame(&data_dir).with_context(|| {
        format!(
            "the bundle records the dataset's camera and collision model: give --dataset DIR if {} moved",
            data_dir.display()
        )
    })?;
    let frame = test_frame(args, &data_dir, dataset_frame)?;
    let encoder = encoder_source(args)?;
    if encoder.is_some() && run.shape.encoder == depthgen_train::model::EncoderKind::Scratch {
        bail!(
            "--encoder-weights: run {} is a scratch baseline (no Depth-Anything encoder)",
            args.run.display()
        );
    }
    if !(args.camera_hz > 0.0 && args.camera_hz <= 1000.0) {
        bail!("--camera-hz {}: expected (0, 1000] Hz", args.camera_hz);
    }
    let req = ExportRequest {
        run_dir: args.run.clone(),
        encoder,
        frame,
        camera: manifest.camera,
        camera_hz: args.camera_hz,
        collision_model: manifest.collision_model,
        nmpc: nmpc_config(args)?,
        git_revision: env!("DEPTHGEN_GIT_REVISION").to_string(),
        cfmpc: cfmpc_builds(args)?,
        cfmpc_source: args.cfmpc_source.clone(),
    };
    if let Some(key) = &args.sign {
        depthgen_export::signing::check_secret_key(key)?;
    }
    let report = write_bundle(&req, &args.out)?;
    out!("{}", report.summary());
    if let Some(key) = &args.sign {
        let signature = depthgen_export::signing::sign_bundle(&report.dir, key)?;
        outln!("signed: {}", signature.display());
    }
    if args.engine {
        build_engines(&report.dir)?;
    }
    Ok(())
}

/// `--frame PNG`, or the dataset's middle frame.
fn test_frame(
    args: &ExportArgs,
    data_dir: &Path,
    dataset_frame: Option<(Vec<u8>, u32, u32)>,
) -> anyhow::Result<(Vec<u8>, u32, u32)> {
    match &args.frame {
        Some(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("--frame {}", path.display()))?;
            decode_png_rgb(&bytes)
                .with_context(|| format!("--frame {}: not an RGB PNG", path.display()))
                .map(|(w, h, rgb)| (rgb, w, h))
        }
        None => dataset_frame.with_context(|| {
            format!(
                "dataset {} has no frames: give --frame PNG",
                data_dir.display()
            )
        }),
    }
}

/// The Depth-Anything weights and settings of `--encoder-weights`, if given.
fn encoder_source(args: &ExportArgs) -> anyhow::Result<Option<EncoderSource>> {
    let Some(w) = &args.encoder_weights else {
        return Ok(None);
    };
    Ok(Some(EncoderSource {
        weights: depthgen_train::weights::resolve(w)?,
        config: EncoderConfig {
            version: args.version.into(),
            pos_interp: args.pos_interp.into(),
            heads: args.heads,
        },
        input: match args.encoder_input {
            InputArg::Camera => EncoderInputChoice::Camera,
            InputArg::Normalized => EncoderInputChoice::Normalized,
        },
    }))
}

/// `--nmpc-config JSON`, or the shipped NMPC settings.
fn nmpc_config(args: &ExportArgs) -> anyhow::Result<NmpcConfig> {
    let Some(path) = &args.nmpc_config else {
        return Ok(NmpcConfig::default());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--nmpc-config {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("--nmpc-config {}: not an NMPC config", path.display()))
}

/// The host's cfmpc (beside this executable) and the aarch64 build when given.
fn cfmpc_builds(args: &ExportArgs) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut builds = Vec::new();
    let host = std::env::current_exe()
        .context("locating this executable")?
        .with_file_name("cfmpc");
    if host.is_file() {
        let target = format!("{}-unknown-linux-gnu", std::env::consts::ARCH);
        builds.push((target, host));
    } else {
        eprintln!(
            "note: no cfmpc beside depthgen ({}); the bundle carries none for this host",
            host.display()
        );
    }
    if let Some(path) = &args.cfmpc_aarch64 {
        if !path.is_file() {
            bail!("--cfmpc-aarch64 {}: no such file", path.display());
        }
        builds.push(("aarch64-unknown-linux-gnu".into(), path.clone()));
    }
    Ok(builds)
}

/// Builds the engines with the bundle's own script where TensorRT is installed.
fn build_engines(dir: &Path) -> anyhow::Result<()> {
    let found = std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join("trtexec").is_file()));
    if !found {
        bail!(
            "--engine: trtexec is not on PATH (TensorRT is not installed here); the bundle is written: run {}/build_engines.sh on the Jetson",
            dir.display()
        );
    }
    let status = std::process::Command::new("sh")
        .arg(dir.join("build_engines.sh"))
        .status()
        .context("running build_engines.sh")?;
    if !status.success() {
        bail!("build_engines.sh failed ({status})");
    }
    Ok(())
}

/// What `bundle verify` prints of the signature.
fn signature_line(check: &depthgen_export::signing::SignatureCheck) -> String {
    use depthgen_export::signing::SignatureCheck;
    match check {
        SignatureCheck::Valid { key_id } => format!("signature: valid (key {key_id})"),
        SignatureCheck::Unchecked => {
            "signature: present, not checked (pass --key depthgen.pub)".to_string()
        }
        SignatureCheck::Unsigned => {
            "signature: none (unsigned bundle; export with --sign to sign it)".to_string()
        }
    }
}

pub fn bundle(args: &BundleArgs) -> anyhow::Result<()> {
    match &args.command {
        BundleCommand::Keygen { out } => {
            let (secret, public) = depthgen_export::signing::keygen(out)?;
            outln!(
                "secret key {} (keep it private), public key {}",
                secret.display(),
                public.display()
            );
            Ok(())
        }
        BundleCommand::Verify {
            bundle,
            probe_cfmpc,
            key,
        } => {
            let options = VerifyOptions {
                probe_cfmpc: *probe_cfmpc,
            };
            // The signature first: a bundle from someone else is not worth running graphs on.
            let signature = depthgen_export::signing::check_signature(bundle, key.as_deref())?;
            let report = verify_bundle(bundle, options)?;
            outln!("{}", signature_line(&signature));
            outln!(
                "{}: {} files match their hashes; decoder grid within {:.1e} m{} of the recorded test case",
                bundle.display(),
                report.files,
                report.grid_error_m,
                report
                    .feature_error
                    .map(|e| format!(", encoder features within {e:.1e}"))
                    .unwrap_or_default()
            );
            for (target, said) in &report.cfmpc {
                outln!("cfmpc-{target}: {said}");
            }
            Ok(())
        }
        BundleCommand::Run { bundle, frames } => run_bundle(bundle, frames),
    }
}
