use std::path::PathBuf;

use clap::Args;

/// Join shards into one output: dataset shards (`gen --shard`) into one dataset, flight shards
/// (`fly --shard`) into one run's report.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  depthgen gen --out data/s0 --shard 0/2 && depthgen gen --out data/s1 --shard 1/2\n  depthgen merge data/s0 data/s1 --out data/all\n  depthgen fly --out f/s0 --worlds 50 --shard 0/2 && depthgen fly --out f/s1 --worlds 50 --shard 1/2\n  depthgen merge f/s0 f/s1 --out f/all"
)]
pub struct MergeArgs {
    /// Folders holding `manifest.shard-I-of-N.json` and their sequences, or `fly --shard`
    /// outputs (`flights.shard-I-of-N.json`; with `--curve`, `curve.shard-I-of-N.json` and a
    /// flight shard in each point's folder).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output folder: a new folder, or the input itself when one folder holds every shard.
    #[arg(long)]
    out: PathBuf,
}

/// Whether `dir` holds a `fly --shard` record (else: a dataset shard).
fn holds_flight_shards(dir: &std::path::Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("flights.shard-") && name.ends_with(".json")
        })
    })
}

pub fn run(args: &MergeArgs) -> anyhow::Result<()> {
    if args
        .inputs
        .iter()
        .any(|d| depthgen_gen::fly::shards::holds_sweep_shard(d))
    {
        let (lines, best) = depthgen_gen::fly::shards::merge_sweep_shards(&args.inputs, &args.out)?;
        out!("{lines}");
        outln!("{best}");
        return Ok(());
    }
    if args
        .inputs
        .iter()
        .any(|d| depthgen_gen::fly::shards::holds_curve_shard(d))
    {
        let md = depthgen_gen::fly::shards::merge_curve_shards(&args.inputs, &args.out)?;
        outln!("{md}");
        return Ok(());
    }
    if args.inputs.iter().any(|d| holds_flight_shards(d)) {
        depthgen_gen::fly::shards::merge_flight_shards(&args.inputs, &args.out)?;
        outln!(
            "merged the flight shards into {}",
            args.out.join("summary.json").display()
        );
        return Ok(());
    }
    let manifest = depthgen_gen::merge::merge(&args.inputs, &args.out)?;
    outln!(
        "merged {} sequences into {}",
        manifest.sequences.len(),
        args.out.join("manifest.json").display()
    );
    Ok(())
}
