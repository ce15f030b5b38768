//! `depthgen bench`: every speed figure of the toolchain in one run, one JSON line each, with the
//! same-machine anchor command to run beside it (`benches/anchors/run.sh`).

use anyhow::Context as _;
use candle_core::{Device, Tensor};
use clap::{Args, ValueEnum};
use depthgen_train::{Compute, Encoder, EncoderConfig, Ops};

#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen bench                      # everything, about 6 minutes on 2 cores\n  depthgen bench --only encoder,import --import-frames 300\n  depthgen bench --only rosbag --rosbag-keep /tmp/rb && benches/anchors/run.sh rosbag /tmp/rb/recording_0.mcap\n\nEach line names its anchor: run it on the same machine for the ratio, e.g.\n  benches/anchors/run.sh ort 266x476 4"
)]
pub struct BenchArgs {
    /// Which benchmarks to run (comma-separated; default all).
    #[arg(long, value_enum, value_delimiter = ',')]
    only: Vec<Which>,
    /// Frames of the synthetic NYU labeled set the import benchmark writes and imports.
    #[arg(long, default_value_t = 1449, value_parser = clap::value_parser!(u32).range(1..))]
    import_frames: u32,
    /// Keep (and reuse) the rosbag benchmark's sample recording in this folder, for its anchor.
    #[arg(long)]
    rosbag_keep: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Which {
    /// Dataset generation at 544x960 and 272x480, one and two threads (`gen --bench`).
    Gen,
    /// Decoder training and decoding, the three variants (`train --bench`).
    Train,
    /// The ViT-S/14 encoder alone at 266x476, batch 4, random weights of the real shapes.
    Encoder,
    /// NYU labeled-set import of a synthetic file of the real one's shape (`import bench`).
    Import,
    /// `import rosbag` of a 10 s, 30 Hz, 640x480 RealSense recording, against real time.
    Rosbag,
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let wanted = |w: Which| args.only.is_empty() || args.only.contains(&w);
    if wanted(Which::Gen) {
        for threads in [1, 2] {
            super::generate::bench(&depthgen_gen::GenConfig::default(), threads)?;
        }
    }
    if wanted(Which::Train) {
        super::train::bench(&depthgen_train::trainer::TrainConfig::default(), false, &[])?;
    }
    if wanted(Which::Encoder) {
        encoder_bench()?;
    }
    if wanted(Which::Import) {
        super::import::bench_synthetic(args.import_frames)?;
    }
    if wanted(Which::Rosbag) {
        if let Some(dir) = &args.rosbag_keep {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("--rosbag-keep {}", dir.display()))?;
        }
        super::import::bench_rosbag(args.rosbag_keep.as_deref())?;
    }
    Ok(())
}

/// The encoder alone on the CPU (fused f32 kernels): median of 3 batches after one warm-up.
fn encoder_bench() -> anyhow::Result<()> {
    const HW: (usize, usize) = (266, 476);
    const BATCH: usize = 4;
    let dir = tempfile::tempdir().context("creating a temporary folder")?;
    let weights = dir.path().join("vits-random.safetensors");
    depthgen_train::encoder::write_random_vits(&weights).context("writing random ViT-S weights")?;
    let device = Device::Cpu;
    let ops = Ops::for_device(&device, Compute::F32);
    let encoder = Encoder::load_with_ops(&weights, EncoderConfig::default(), &device, ops)
        .context("loading the random ViT-S weights")?;
    let x = Tensor::randn(0f32, 1.0, (BATCH, 3, HW.0, HW.1), &device)?;
    let mut failure = None;
    let batch_s = super::train::median_s(3, || {
        if failure.is_none()
            && let Err(e) = encoder.forward(&x)
        {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e).context("running the encoder");
    }
    let (h, w) = HW;
    let threads = rayon::current_num_threads();
    let gflop_per_image = vits14_flops(h, w) / 1e9;
    let gflops = gflop_per_image * BATCH as f64 / batch_s;
    let peak = depthgen_train::peak::fma_peak(threads, 3);
    outln!(
        "{}",
        serde_json::json!({
            "bench": "encoder", "model": "vits14 (random weights)", "device": "cpu",
            "threads": threads, "input": format!("{h}x{w}"),
            "batch": BATCH, "ms_per_batch": batch_s * 1e3,
            "images_per_s": BATCH as f64 / batch_s,
            "gflop_per_image": gflop_per_image, "gflops_per_s": gflops,
            "fma_peak_gflops_per_s": peak.map(|p| p.gflops),
            "fma_peak_isa": peak.map(|p| p.isa.name()),
            "of_fma_peak": peak.map(|p| gflops / p.gflops),
            "anchor": format!("benches/anchors/run.sh ort {h}x{w} {BATCH}"),
            "anchor_pytorch": format!("benches/anchors/run.sh encoder {h}x{w} {BATCH}"),
            "target": "1.2x the onnxruntime anchor's images_per_s",
        })
    );
    Ok(())
}

/// FLOPs of one ViT-S/14 forward pass at `h x w` (multiply-adds count 2): per block the qkv,
/// projection and MLP products over the patch tokens and the class token, and attention's two
/// products per head; the patch embedding once.
fn vits14_flops(h: usize, w: usize) -> f64 {
    const DIM: f64 = 384.0;
    const BLOCKS: f64 = 12.0;
    let patches = ((h / 14) * (w / 14)) as f64;
    let tokens = patches + 1.0;
    let linear = 2.0 * tokens * DIM * (3.0 * DIM + DIM + 2.0 * 4.0 * DIM);
    let attention = 2.0 * 2.0 * tokens * tokens * DIM;
    let patch_embed = 2.0 * patches * (3.0 * 14.0 * 14.0) * DIM;
    BLOCKS * (linear + attention) + patch_embed
}

/// CPU seconds this process has used so far, all threads (llvmpipe's render threads included),
/// from `/proc/self/stat`; `None` where that is not readable (not Linux).
pub(super) fn process_cpu_s() -> Option<f64> {
    cpu_s_of_stat(&std::fs::read_to_string("/proc/self/stat").ok()?)
}

/// CPU seconds since `before` (a [`process_cpu_s`] reading); `None` where either is missing.
pub(super) fn process_cpu_s_since(before: Option<f64>) -> Option<f64> {
    process_cpu_s()
        .zip(before)
        .map(|(after, before)| after - before)
}

/// utime + stime of a `/proc/PID/stat` line, in seconds. The fields count in USER_HZ ticks,
/// which Linux fixes at 100 a second for this interface.
fn cpu_s_of_stat(stat: &str) -> Option<f64> {
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let (_, rest) = stat.rsplit_once(')')?;
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vits14_flops_by_hand() {
        // 266x476: 19 x 34 = 646 patches, 647 tokens. Per block: 2 x 647 x 384 x 4608 (qkv,
        // projection, MLP) + 4 x 647^2 x 384 (scores and values); the patch embedding
        // 2 x 646 x 588 x 384.
        let block: u64 = 2 * 647 * 384 * 4608 + 4 * 647 * 647 * 384;
        let want = 12 * block + 2 * 646 * 588 * 384u64;
        assert_eq!(vits14_flops(266, 476), want as f64);
        // A remainder past a multiple of 14 is dropped, as the stride-14 patch embedding does.
        assert_eq!(vits14_flops(279, 489), want as f64);
    }

    #[test]
    fn cpu_time_is_utime_plus_stime() {
        // Fields 14 and 15 (utime 1234, stime 56); the name holds a space and a parenthesis.
        let stat = "4242 (depth gen) x) R 1 4242 4242 0 -1 4194304 150 0 0 0 1234 56 0 0 20 0 3";
        assert_eq!(cpu_s_of_stat(stat), Some(12.9));
        assert_eq!(cpu_s_of_stat("4242 (depthgen) R 1"), None);
        assert!(process_cpu_s().is_some_and(|s| s >= 0.0));
    }
}
