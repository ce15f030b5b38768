//! `depthgen convert DATASET --to rosbag2 --out DIR`: a dataset as rosbag2 bags for ROS 2.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, ValueEnum};
use depthgen_datasets::rosbag::{self, DepthEncoding};

/// Convert a dataset for other tools: rosbag2 bags that `ros2 bag play` replays.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen convert data/d1 --to rosbag2 --out bags/d1\n  depthgen convert data/d1 --to rosbag2 --out bags/d1-m --depth-encoding 32fc1\n  ros2 bag play bags/d1/seq-00000    # in a ROS 2 shell\n\nOne bag per sequence (MCAP storage, metadata.yaml): /camera/camera/color/image_raw (rgb8),\n/camera/camera/aligned_depth_to_color/image_raw, /camera/camera/color/camera_info, /tf, /tf_static,\n/odom (nav_msgs/Odometry), /depthgen/labels (std_msgs/String, the labels as JSON)."
)]
pub struct ConvertArgs {
    /// Dataset folder (with manifest.json).
    dataset: PathBuf,
    /// The format to write: rosbag2 (MCAP storage, one bag folder per sequence).
    #[arg(long, value_enum)]
    to: Target,
    /// Output folder, new or empty (written as OUT.partial, renamed when complete).
    #[arg(long)]
    out: PathBuf,
    /// Depth as 16uc1 (millimetres, 0 = no depth, as a RealSense publishes it) or 32fc1
    /// (metres, +inf where nothing was hit).
    #[arg(long, value_enum, default_value_t = DepthArg::Mono16)]
    depth_encoding: DepthArg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Target {
    Rosbag2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum DepthArg {
    #[value(name = "16uc1")]
    Mono16,
    #[value(name = "32fc1")]
    Float32,
}

pub fn run(args: &ConvertArgs) -> anyhow::Result<()> {
    let Target::Rosbag2 = args.to;
    let depth = match args.depth_encoding {
        DepthArg::Mono16 => DepthEncoding::Mono16Mm,
        DepthArg::Float32 => DepthEncoding::Float32M,
    };
    let summary = rosbag::convert_dataset(&args.dataset, &args.out, depth)
        .with_context(|| format!("converting {}", args.dataset.display()))?;
    outln!(
        "{} bags, {} messages in {}",
        summary.bags.len(),
        summary.messages,
        args.out.display()
    );
    Ok(())
}
