use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use clap::{Args, Subcommand, ValueEnum};
use depthgen_datasets::Split;
use depthgen_datasets::import::folders::{FolderSource, Layout, RgbdOptions};
use depthgen_datasets::import::nyu::{NyuDepth, NyuLabeled};
use depthgen_datasets::import::rosbag::{RosbagOptions, RosbagSource};
use depthgen_datasets::import::testdata::SyntheticLabeledSet;
use depthgen_datasets::import::{Crop, FrameSource, ImportSettings, import};
use depthgen_deploy::CollisionModel;

/// Import real RGB-D data (NYU Depth V2 and RGB-D folders) into the dataset format, with labels.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen import nyu-labeled nyu_depth_v2_labeled.mat --splits splits.mat --out data/nyu\n  depthgen import nyu-labeled nyu_depth_v2_labeled.mat --splits splits.mat --out data/nyu-eigen --crop eigen --depth filled\n  depthgen import bts sync/ --out data/nyu-bts-train --split train\n  depthgen import fast-depth nyudepthv2/ --out data/nyu-fd\n  depthgen import rgbd capture/ --out data/capture --depth-scale 0.001 --fx 525 --fy 525 --cx 319.5 --cy 239.5\n  depthgen import bench --frames 1449"
)]
pub struct ImportArgs {
    #[command(subcommand)]
    format: ImportFormat,
}

#[derive(Debug, Subcommand)]
enum ImportFormat {
    /// NYU Depth V2's labeled set: nyu_depth_v2_labeled.mat (v7.3) with the official splits.mat.
    #[command(
        after_help = "Examples:\n  depthgen import nyu-labeled nyu_depth_v2_labeled.mat --splits splits.mat --out data/nyu\n  depthgen import nyu-labeled nyu_depth_v2_labeled.mat --splits splits.mat --out data/nyu-eigen --crop eigen --depth filled --speed 2"
    )]
    NyuLabeled(NyuArgs),
    /// BTS-style folders: rgb_NNNNN.jpg beside sync_depth_NNNNN.png (uint16 mm), one per scene.
    #[command(
        after_help = "Examples:\n  depthgen import bts sync --out data/nyu-bts-train --split train\n  depthgen import bts official_splits --out data/nyu-bts   # train/ and test/ folders give the split"
    )]
    Bts(FolderArgs),
    /// fast-depth's layout: one .h5 per frame with `rgb` (3, H, W) and `depth` (H, W) in m.
    #[command(
        after_help = "Examples:\n  depthgen import fast-depth nyudepthv2 --out data/nyu-fd   # train/ is train, val/ is NYU's test set"
    )]
    FastDepth(FolderArgs),
    /// A generic folder: rgb/NAME.{png,jpg} with depth/NAME.png (16-bit), scale and intrinsics.
    #[command(
        after_help = "Examples:\n  depthgen import rgbd capture --out data/capture --depth-scale 0.001 --fx 525 --fy 525 --cx 319.5 --cy 239.5\n  depthgen import rgbd capture --out data/capture --intrinsics camera.toml --split test"
    )]
    Rgbd(RgbdArgs),
    /// A recorded flight: a rosbag2 bag (MCAP or sqlite3) with colour, aligned depth, CameraInfo,
    /// nav_msgs/Odometry and the camera mount on /tf_static; labelled with the real motion.
    #[command(
        after_help = "Examples:\n  depthgen import rosbag flight1/ --out data/real1            # realsense-ros topics found by name\n  depthgen import rosbag flight1/ --out data/real1 --odometry /fmu/out/vehicle_odometry --depth-scale 0.0001\n  depthgen import rosbag run.mcap --out data/zed --color /zed/zed_node/rgb/image_rect_color"
    )]
    Rosbag(RosbagArgs),
    /// Benchmark: write a synthetic labeled set of the real one's shape, import it, print JSON.
    #[command(
        after_help = "Examples:\n  depthgen import bench                       # 1449 frames, deflate-compressed like MATLAB's file\n  depthgen import bench --frames 200 --uncompressed --compression lz4"
    )]
    Bench(BenchArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DepthArg {
    /// rawDepths: the sensor's depth, holes as missing (+inf), as BTS extracts it.
    Raw,
    /// depths: NYU's inpainted depth without holes.
    Filled,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CropArg {
    /// The full 640 x 480 frame.
    None,
    /// Eigen's evaluation crop, rows 45..471, columns 41..601.
    Eigen,
    /// Inside the labeled set's white border, rows 7..474, columns 7..632.
    Border,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum SplitArg {
    Train,
    Val,
    Test,
}

/// Settings every format shares.
#[derive(Debug, Args)]
struct CommonArgs {
    /// Output dataset folder (sequences and manifest.json appear there).
    #[arg(long)]
    out: PathBuf,
    /// Virtual forward speed for TTC and collision probability, m/s (the frames do not move).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    speed: f64,
    /// Virtual camera pitch, degrees, positive nose up (moves the corridor in the image).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pitch_deg: f64,
    /// Crop of NYU's 640 x 480 frames (not for the generic layout).
    #[arg(long, value_enum, default_value_t = CropArg::None)]
    crop: CropArg,
    /// Share of the training scenes moved into val, chosen by scene.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Seed of the val carving.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace a dataset in --out that was imported with other settings or sources.
    #[arg(long)]
    force: bool,
    /// Chunk compression of the sequences.
    #[arg(long, value_enum, default_value_t = CompressionArg::Zstd)]
    compression: CompressionArg,
    /// Compressor level: zstd -7..=19 (default -1), lz4 0..=12 (default 0, lz4's own); ignored
    /// with `--compression none`.
    #[arg(long, allow_hyphen_values = true)]
    compression_level: Option<i32>,
    /// How the exact depth is stored (plain 32FC1 by default: sensor depth is too noisy for the
    /// coding to pay).
    #[arg(long, value_enum, default_value_t = DepthStorageArg::Raw32)]
    depth_storage: DepthStorageArg,
    /// Resample every frame to this dataset's camera and label with its collision model, so the
    /// import trains beside it (`train --data DATASET --data OUT`); its field of view must lie
    /// within the source's.
    #[arg(long, value_name = "DATASET")]
    camera_like: Option<PathBuf>,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Args)]
struct NyuArgs {
    /// nyu_depth_v2_labeled.mat (MATLAB v7.3 / HDF5).
    mat: PathBuf,
    /// The official split file splits.mat (trainNdxs, testNdxs).
    #[arg(long)]
    splits: PathBuf,
    /// Which depth to import.
    #[arg(long, value_enum, default_value_t = DepthArg::Raw)]
    depth: DepthArg,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct FolderArgs {
    /// The folder to import (searched six levels deep; each folder with frames is a scene).
    dir: PathBuf,
    /// Split of every scene (default: from a `train` / `test` folder in the path, else train).
    #[arg(long, value_enum)]
    split: Option<SplitArg>,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct RosbagArgs {
    /// The bag: a folder with metadata.yaml and its .mcap / .db3 files, or one such file.
    bag: PathBuf,
    /// The colour topic: sensor_msgs/Image or CompressedImage (JPEG / PNG) [default:
    /// realsense-ros 4.x / 3.x, ZED names, raw before compressed].
    #[arg(long)]
    color: Option<String>,
    /// The depth topic, aligned to colour: Image (16UC1, 32FC1) or CompressedImage
    /// (compressedDepth PNG).
    #[arg(long)]
    depth: Option<String>,
    /// The colour camera's sensor_msgs/CameraInfo topic.
    #[arg(long)]
    camera_info: Option<String>,
    /// The nav_msgs/Odometry or px4_msgs/VehicleOdometry topic [default:
    /// /fmu/out/vehicle_odometry, else the bag's only one].
    #[arg(long)]
    odometry: Option<String>,
    /// The tf frame the odometry poses [default: its child_frame_id; base_link for PX4].
    #[arg(long)]
    body_frame: Option<String>,
    /// The camera's optical tf frame [default: the colour images' frame_id].
    #[arg(long)]
    camera_frame: Option<String>,
    /// Metres per 16UC1 unit (RealSense 0.001; the D405's 0.0001).
    #[arg(long, default_value_t = 0.001)]
    depth_scale: f64,
    /// Largest stamp difference between a colour frame and its depth frame, ms.
    #[arg(long, default_value_t = 10.0)]
    pair_tolerance_ms: f64,
    /// A gap between colour frames longer than this starts a new sequence, s.
    #[arg(long, default_value_t = 0.5)]
    split_gap: f64,
    /// Use frames whose CameraInfo has non-zero distortion as they are.
    #[arg(long)]
    ignore_distortion: bool,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct RgbdArgs {
    /// The folder: rgb/ and depth/ in it, or in each of its scene folders.
    dir: PathBuf,
    /// Metres per depth-PNG unit (0.001: millimetres).
    #[arg(long)]
    depth_scale: Option<f64>,
    /// Focal length x, px.
    #[arg(long)]
    fx: Option<f64>,
    /// Focal length y, px.
    #[arg(long)]
    fy: Option<f64>,
    /// Principal point x, px (pixel centres at +0.5).
    #[arg(long)]
    cx: Option<f64>,
    /// Principal point y, px.
    #[arg(long)]
    cy: Option<f64>,
    /// TOML with depth_scale_m, fx, fy, cx, cy (flags override its values).
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// Split of every scene (default: from a `train` / `test` folder in the path, else train).
    #[arg(long, value_enum)]
    split: Option<SplitArg>,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct BenchArgs {
    /// Frames of the synthetic labeled set (the real one has 1449).
    #[arg(long, default_value_t = 1449, value_parser = clap::value_parser!(u32).range(1..))]
    frames: u32,
    /// Keep the synthetic files in this folder (default: a temporary folder, removed after); a
    /// later run with the same --frames and --uncompressed reuses them instead of writing again.
    #[arg(long)]
    keep: Option<PathBuf>,
    /// Store the synthetic set contiguous, without MATLAB's per-frame deflate.
    #[arg(long)]
    uncompressed: bool,
    /// Chunk compression of the imported sequences.
    #[arg(long, value_enum, default_value_t = CompressionArg::Zstd)]
    compression: CompressionArg,
    /// Compressor level: zstd -7..=19 (default -1), lz4 0..=12 (default 0, lz4's own); ignored
    /// with `--compression none`.
    #[arg(long, allow_hyphen_values = true)]
    compression_level: Option<i32>,
    /// How the exact depth is stored (plain 32FC1 by default: sensor depth is too noisy for the
    /// coding to pay).
    #[arg(long, value_enum, default_value_t = DepthStorageArg::Raw32)]
    depth_storage: DepthStorageArg,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DepthStorageArg {
    /// Exact f32 losslessly coded on /camera/depth_exact, a 16-bit mm preview on /camera/depth.
    Coded,
    /// Exact f32 as plain 32FC1 on /camera/depth (format 1's layout; the smaller one for noisy sensor depth).
    Raw32,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CompressionArg {
    /// zstd, level -1 by default: its fast mode skips the Huffman pass that sensor depth
    /// barely pays for (about 3 % more bytes than level 1).
    Zstd,
    /// lz4: faster, larger files.
    Lz4,
    /// No chunk compression.
    None,
}

impl CompressionArg {
    /// The writer options for this compression at `level` (its default when `None`).
    fn writer(
        self,
        level: Option<i32>,
        depth: DepthStorageArg,
    ) -> anyhow::Result<depthgen_datasets::WriterOptions> {
        use depthgen_datasets::ChunkCompression as C;
        let (compression, default_level) = match self {
            Self::Zstd => (C::Zstd, -1),
            Self::Lz4 => (C::Lz4, 0),
            Self::None => (C::None, 0),
        };
        let options = depthgen_datasets::WriterOptions {
            depth: match depth {
                DepthStorageArg::Coded => depthgen_datasets::DepthStorage::Coded,
                DepthStorageArg::Raw32 => depthgen_datasets::DepthStorage::Raw32,
            },
            compression,
            compression_level: level.unwrap_or(default_level),
            ..Default::default()
        };
        options
            .validate()
            .map_err(|what| anyhow::anyhow!("--compression-level: {what}"))?;
        Ok(options)
    }
}

fn split_of(arg: Option<SplitArg>) -> Option<Split> {
    arg.map(|s| match s {
        SplitArg::Train => Split::Train,
        SplitArg::Val => Split::Val,
        SplitArg::Test => Split::Test,
    })
}

fn settings_of(common: &CommonArgs) -> anyhow::Result<ImportSettings> {
    let like = match &common.camera_like {
        Some(dir) => {
            let path = dir.join("manifest.json");
            let m = depthgen_datasets::Manifest::read(&path)
                .with_context(|| format!("--camera-like {}", dir.display()))?;
            Some((m.camera, m.collision_model))
        }
        None => None,
    };
    let settings = ImportSettings {
        forward_speed_mps: common.speed,
        pitch_deg: common.pitch_deg,
        collision_model: like.map_or_else(CollisionModel::default, |l| l.1),
        resample_to: like.map(|l| l.0),
        val_fraction: common.val_fraction,
        seed: common.seed,
        crop: match common.crop {
            CropArg::None => Crop::None,
            CropArg::Eigen => Crop::Eigen,
            CropArg::Border => Crop::Border,
        },
        writer: common
            .compression
            .writer(common.compression_level, common.depth_storage)?,
        ..ImportSettings::default()
    };
    settings
        .validate()
        .map_err(|e| anyhow::anyhow!("--speed / --pitch-deg / --val-fraction: {e}"))?;
    Ok(settings)
}

/// The generic layout's scale and intrinsics from the TOML file and the flags.
fn rgbd_options(args: &RgbdArgs) -> anyhow::Result<RgbdOptions> {
    #[derive(serde::Deserialize, Default)]
    #[serde(deny_unknown_fields)]
    struct FileOptions {
        depth_scale_m: Option<f64>,
        fx: Option<f64>,
        fy: Option<f64>,
        cx: Option<f64>,
        cy: Option<f64>,
    }
    let file: FileOptions = match &args.intrinsics {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--intrinsics {}", path.display()))?;
            toml::from_str(&text).with_context(|| {
                format!(
                    "--intrinsics {}: expected TOML with depth_scale_m, fx, fy, cx, cy",
                    path.display()
                )
            })?
        }
        None => FileOptions::default(),
    };
    let need = |flag: &str, a: Option<f64>, b: Option<f64>| {
        a.or(b).with_context(|| {
            format!("--{flag}: required for the generic layout (or give it in --intrinsics FILE)")
        })
    };
    Ok(RgbdOptions {
        depth_scale_m: need("depth-scale", args.depth_scale, file.depth_scale_m)?,
        fx: need("fx", args.fx, file.fx)?,
        fy: need("fy", args.fy, file.fy)?,
        cx: need("cx", args.cx, file.cx)?,
        cy: need("cy", args.cy, file.cy)?,
    })
}

/// Imports `source` with a progress bar and prints the summary.
fn run_import(source: &dyn FrameSource, common: &CommonArgs) -> anyhow::Result<()> {
    let settings = settings_of(common)?;
    let total: usize = source.scenes().iter().map(|s| s.frames.len()).sum();
    let bar = super::generate::progress_bar(total as u64, common.quiet);
    let tick = bar.clone();
    let started = Instant::now();
    let summary = import(source, &settings, &common.out, common.force, &move |n| {
        tick.inc(n);
    })
    .with_context(|| format!("importing into {}", common.out.display()))?;
    bar.finish_and_clear();
    if !common.quiet {
        let m = &summary.manifest;
        let frames: u32 = m.sequences.iter().map(|s| s.record.frames).sum();
        outln!(
            "{frames} frames in {} scenes ({} train, {} val, {} test; {} kept from an earlier run) in {:.1} s: {}",
            m.sequences.len(),
            m.splits.train.len(),
            m.splits.val.len(),
            m.splits.test.len(),
            summary.reused,
            started.elapsed().as_secs_f64(),
            common.out.join("manifest.json").display()
        );
        if let Some(line) = missing_depth_line(m) {
            outln!("{line}");
        }
    }
    Ok(())
}

/// "depth missing in 12.3% of the pixels (worst scene: kitchen_0001, 31.0%)", from the records.
fn missing_depth_line(m: &depthgen_datasets::Manifest) -> Option<String> {
    let scenes: Vec<(&str, f64, usize)> = m
        .sequences
        .iter()
        .filter_map(|s| s.record.import.as_ref())
        .map(|i| {
            (
                i.scene.as_str(),
                i.missing_depth_mean(),
                i.missing_depth.len(),
            )
        })
        .collect();
    let frames: usize = scenes.iter().map(|s| s.2).sum();
    if frames == 0 {
        return None;
    }
    let mean = scenes.iter().map(|s| s.1 * s.2 as f64).sum::<f64>() / frames as f64;
    let worst = scenes.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
    Some(format!(
        "depth missing in {:.1}% of the pixels (worst scene: {}, {:.1}%; per frame in each record's import.missing_depth)",
        mean * 100.0,
        worst.0,
        worst.1 * 100.0
    ))
}

pub fn run(args: &ImportArgs) -> anyhow::Result<()> {
    match &args.format {
        ImportFormat::NyuLabeled(a) => {
            settings_of(&a.common)?;
            let depth = match a.depth {
                DepthArg::Raw => NyuDepth::Raw,
                DepthArg::Filled => NyuDepth::Filled,
            };
            let source = NyuLabeled::open(&a.mat, &a.splits, depth)
                .with_context(|| format!("opening {}", a.mat.display()))?;
            run_import(&source, &a.common)
        }
        ImportFormat::Bts(a) | ImportFormat::FastDepth(a) => {
            settings_of(&a.common)?;
            let layout = if matches!(args.format, ImportFormat::Bts(_)) {
                Layout::Bts
            } else {
                Layout::FastDepth
            };
            let source = FolderSource::open(&a.dir, layout, split_of(a.split), None)
                .with_context(|| format!("opening {}", a.dir.display()))?;
            run_import(&source, &a.common)
        }
        ImportFormat::Rgbd(a) => {
            settings_of(&a.common)?;
            let options = rgbd_options(a)?;
            let source = FolderSource::open(&a.dir, Layout::Rgbd, split_of(a.split), Some(options))
                .with_context(|| format!("opening {}", a.dir.display()))?;
            run_import(&source, &a.common)
        }
        ImportFormat::Rosbag(a) => import_rosbag(a),
        ImportFormat::Bench(a) => bench(a),
    }
}

/// `import rosbag`: the bag's frames labelled with the recorded motion (the virtual --speed and
/// --pitch-deg of still frames do not apply).
fn import_rosbag(a: &RosbagArgs) -> anyhow::Result<()> {
    settings_of(&a.common)?;
    if a.common.speed != 1.0 || a.common.pitch_deg != 0.0 {
        anyhow::bail!(
            "--speed / --pitch-deg: a recorded flight is labelled with its own motion (they are for still frames)"
        );
    }
    for (flag, v, ok) in [
        (
            "--pair-tolerance-ms",
            a.pair_tolerance_ms,
            (0.0..=1000.0).contains(&a.pair_tolerance_ms),
        ),
        (
            "--split-gap",
            a.split_gap,
            a.split_gap > 0.0 && a.split_gap <= 3600.0,
        ),
    ] {
        if !ok {
            anyhow::bail!("{flag} {v}: out of range (tolerance 0..=1000 ms, gap (0, 3600] s)");
        }
    }
    let options = RosbagOptions {
        color: a.color.clone(),
        depth: a.depth.clone(),
        camera_info: a.camera_info.clone(),
        odometry: a.odometry.clone(),
        depth_scale: a.depth_scale,
        pair_tolerance_s: a.pair_tolerance_ms * 1e-3,
        split_gap_s: a.split_gap,
        ignore_distortion: a.ignore_distortion,
        body_frame: a.body_frame.clone(),
        camera_frame: a.camera_frame.clone(),
        ..RosbagOptions::default()
    };
    // rosbag2's zstd file compression inflates under --out, and is removed after.
    let out_existed = a.common.out.exists();
    let scratch = a.common.out.join(".rosbag-inflated");
    let options = RosbagOptions {
        scratch: Some(scratch.clone()),
        ..options
    };
    let result = open_and_import_rosbag(a, &options);
    if scratch.exists() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    if !out_existed && result.is_err() {
        // Only the scratch folder was made: leave nothing behind.
        let _ = std::fs::remove_dir(&a.common.out);
    }
    result
}

fn open_and_import_rosbag(a: &RosbagArgs, options: &RosbagOptions) -> anyhow::Result<()> {
    let source = RosbagSource::open(&a.bag, options)
        .with_context(|| format!("opening {}", a.bag.display()))?;
    if !a.common.quiet {
        eprintln!("{}", source.topic_summary());
    }
    if !a.common.quiet && !source.skipped.is_empty() {
        eprintln!(
            "colour frames left out: {}",
            serde_json::to_string(&source.skipped)?
        );
    }
    if source.frame_count() == 0 {
        anyhow::bail!(
            "{}: no colour frame has a depth frame and a pose in tolerance ({})",
            a.bag.display(),
            serde_json::to_string(&source.skipped)?
        );
    }
    run_import(&source, &a.common)
}

/// `import bench --frames FRAMES` with every other flag at its default, in a temporary folder.
pub(super) fn bench_synthetic(frames: u32) -> anyhow::Result<()> {
    use clap::FromArgMatches as _;
    let frames = frames.to_string();
    let matches = BenchArgs::augment_args(clap::Command::new("bench")).try_get_matches_from([
        "bench",
        "--frames",
        frames.as_str(),
    ])?;
    bench(&BenchArgs::from_arg_matches(&matches)?)
}

/// `import rosbag` of a synthetic 30 Hz 640 x 480 RealSense recording (10 s, [`SampleRecording`]'s
/// default), timed against the recording's length; one JSON line. The bag is kept in `keep` (and
/// reused from there) for the rosbags anchor to read the same file.
pub(super) fn bench_rosbag(keep: Option<&Path>) -> anyhow::Result<()> {
    use clap::FromArgMatches as _;
    use depthgen_datasets::import::rosbag::sample::SampleRecording;
    let temp = tempfile::tempdir().context("creating a temporary folder")?;
    let dir = keep.unwrap_or(temp.path());
    let recording = SampleRecording::default();
    let bag = dir.join("recording_0.mcap");
    let started = Instant::now();
    if !bag.exists() {
        recording
            .write(dir)
            .with_context(|| format!("writing the sample recording in {}", dir.display()))?;
    }
    let write_s = started.elapsed().as_secs_f64();
    let out = temp.path().join("imported");
    let bag_arg = bag.to_string_lossy().into_owned();
    let out_arg = out.to_string_lossy().into_owned();
    let matches = RosbagArgs::augment_args(clap::Command::new("rosbag"))
        .try_get_matches_from(["rosbag", &bag_arg, "--out", &out_arg, "--quiet"])?;
    let args = RosbagArgs::from_arg_matches(&matches)?;
    let started = Instant::now();
    let cpu_before = super::bench::process_cpu_s();
    import_rosbag(&args)?;
    let import_s = started.elapsed().as_secs_f64();
    let cpu_s = super::bench::process_cpu_s_since(cpu_before);
    let duration_s = recording.duration_s();
    let line = serde_json::json!({
        "bench": "import_rosbag",
        "frames": recording.frames,
        "size": [recording.width, recording.height],
        "fps": recording.fps,
        "storage": "mcap (uncompressed chunks, rosbag2's default)",
        "bag_bytes": std::fs::metadata(&bag).map(|m| m.len()).unwrap_or(0),
        "threads": rayon::current_num_threads(),
        "write_sample_s": write_s,
        "recording_s": duration_s,
        "import_s": import_s,
        "x_real_time": duration_s / import_s,
        "cores_busy": cpu_s.map(|s| s / import_s),
        "target_x_real_time": 3.0,
        "anchor": format!("benches/anchors/run.sh rosbag {}", if keep.is_some() { bag_arg.as_str() } else { "BAG (keep it with --rosbag-keep DIR)" }),
    });
    outln!("{line}");
    Ok(())
}

/// Writes a synthetic labeled set (640 x 480, compressed like MATLAB's, 3 frames a scene,
/// 80 % train), imports it and prints one JSON line with the import rate.
fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    let temp;
    let dir: &Path = match &args.keep {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("--keep {}", d.display()))?;
            d
        }
        None => {
            temp = tempfile::tempdir().context("creating a temporary folder")?;
            temp.path()
        }
    };
    // A bad flag fails before the synthetic set is written (minutes for the real size).
    let settings = ImportSettings {
        writer: args
            .compression
            .writer(args.compression_level, args.depth_storage)?,
        ..ImportSettings::default()
    };
    let n = args.frames as usize;
    let started = Instant::now();
    let set = SyntheticLabeledSet::in_folder(dir, n, !args.uncompressed);
    let reusable = set
        .write(args.keep.is_some())
        .context("writing the synthetic labeled set")?;
    let (mat, splits) = (&set.mat, &set.splits);
    let write_s = started.elapsed().as_secs_f64();
    let out = dir.join("imported");
    if out.exists() {
        std::fs::remove_dir_all(&out).with_context(|| format!("clearing {}", out.display()))?;
    }
    let started = Instant::now();
    let cpu_before = super::bench::process_cpu_s();
    let source = NyuLabeled::open(mat, splits, NyuDepth::Raw)?;
    let open_s = started.elapsed().as_secs_f64();
    let summary = import(&source, &settings, &out, false, &|_| {})?;
    let import_s = started.elapsed().as_secs_f64();
    let cpu_s = super::bench::process_cpu_s_since(cpu_before);
    let bytes: u64 = summary.manifest.sequences.iter().map(|s| s.bytes).sum();
    let mat_bytes = std::fs::metadata(mat).map(|m| m.len()).unwrap_or(0);
    let line = serde_json::json!({
        "bench": "import_nyu_labeled",
        "frames": n,
        "size": [640, 480],
        "threads": rayon::current_num_threads(),
        "source_deflate": !args.uncompressed,
        "compression": format!("{:?}", args.compression).to_lowercase(),
        "compression_level": settings.writer.compression_level,
        "depth_storage": format!("{:?}", args.depth_storage).to_lowercase(),
        "mat_bytes": mat_bytes,
        "write_synthetic_s": write_s,
        "synthetic_reused": reusable,
        "open_and_hash_s": open_s,
        "import_s": import_s,
        "frames_per_s": n as f64 / import_s,
        "ms_per_frame_summed_over_threads": {
            "read": summary.times.read_s * 1e3 / n as f64,
            "labels": summary.times.label_s * 1e3 / n as f64,
            "png": summary.times.png_s * 1e3 / n as f64,
            "write": summary.times.write_s * 1e3 / n as f64,
        },
        "dataset_bytes_per_frame": bytes as f64 / n as f64,
        // Open, hash and import, every thread: on 2 cores 100 frames/s needs under 20 ms.
        "cpu_ms_per_frame": cpu_s.map(|s| s * 1e3 / n as f64),
        "cores_busy": cpu_s.map(|s| s / import_s),
        "target_frames_per_s": 100,
        "anchor": null,
    });
    outln!("{line}");
    Ok(())
}
