use std::path::PathBuf;

use clap::Args;

/// Join shard manifests into one dataset.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen gen --out data/s0 --shard 0/2 && depthgen gen --out data/s1 --shard 1/2\n  depthgen merge data/s0 data/s1 --out data/all"
)]
pub struct MergeArgs {
    /// Folders holding `manifest.shard-I-of-N.json` and their sequences.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output dataset folder: a new folder, or the input itself when one folder holds every shard.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &MergeArgs) -> anyhow::Result<()> {
    let manifest = depthgen_gen::merge::merge(&args.inputs, &args.out)?;
    outln!(
        "merged {} sequences into {}",
        manifest.sequences.len(),
        args.out.join("manifest.json").display()
    );
    Ok(())
}
