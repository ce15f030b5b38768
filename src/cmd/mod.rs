use clap::{Parser, Subcommand};

/// `println!` for the CLI's results: an error (not a panic) when stdout is closed, so that
/// `depthgen stats DIR | head -1` ends quietly (see `main`).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*).map_err($crate::cmd::StdoutClosed::from_io)?
    }};
}

/// `print!` with the same handling as [`outln!`].
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*).map_err($crate::cmd::StdoutClosed::from_io)?
    }};
}

/// Writing a result to stdout failed; `BrokenPipe` means the reader went away (`| head`).
#[derive(Debug, thiserror::Error)]
#[error("writing to stdout: {0}")]
pub struct StdoutClosed(pub std::io::Error);

impl StdoutClosed {
    /// Wraps the io error for `?` in functions returning `anyhow::Result`.
    pub fn from_io(e: std::io::Error) -> anyhow::Error {
        anyhow::Error::new(Self(e))
    }

    /// Whether `e` is a write to a stdout whose reader has gone (a closed pipe).
    pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
        e.chain().any(|c| {
            c.downcast_ref::<Self>()
                .is_some_and(|s| s.0.kind() == std::io::ErrorKind::BrokenPipe)
        })
    }
}

mod augment;
mod bench;
mod convert;
mod encode;
mod export;
mod fly;
mod generate;
mod import;
mod inspect;
mod merge;
mod nmpc;
mod recipe;
mod shard;
mod slurm;
mod stats;
mod train;
mod world;

/// depthgen: datasets, training and deployment for vision-based quadrotor collision avoidance.
#[derive(Debug, Parser)]
#[command(name = "depthgen", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate simulated flight datasets (MuJoCo, RGB + exact depth, MCAP).
    Gen(generate::GenArgs),
    /// Write one procedural world as MJCF, to open in MuJoCo's viewer.
    World(world::WorldArgs),
    /// Import real RGB-D data: NYU Depth V2 (labeled .mat, BTS, fast-depth) and RGB-D folders.
    Import(import::ImportArgs),
    /// Convert a dataset for ROS 2: rosbag2 bags (MCAP) that `ros2 bag play` replays.
    Convert(convert::ConvertArgs),
    /// Join shard manifests (from `gen --shard I/N`) into one dataset.
    Merge(merge::MergeArgs),
    /// Draw a dataset: frames with collision box and grid, depth, histograms, world maps.
    Inspect(inspect::InspectArgs),
    /// Closed-loop flights through cluttered worlds: success / collision / timeout per perception.
    Fly(fly::FlyArgs),
    /// The collision-aware NMPC: closed-loop scenario simulations.
    Nmpc(nmpc::NmpcArgs),
    /// Augmentations with torchvision semantics: expand a dataset, or apply one op to a PNG.
    Augment(augment::AugmentArgs),
    /// Encode one image with the frozen Depth-Anything-S encoder (four intermediate layers).
    Encode(encode::EncodeArgs),
    /// Cache encoder features of a dataset, one safetensors file per sequence.
    Features(encode::FeaturesArgs),
    /// Train the bin-softmax decoder on cached features (or the scratch baseline on RGB).
    Train(train::TrainArgs),
    /// Evaluate a trained run: metrics JSON beside the constant-mean baseline, panels, curves.
    Eval(train::EvalArgs),
    /// Train a grid of settings and tabulate train / test loss (thesis table 2.3).
    Ablate(train::AblateArgs),
    /// Export a trained run for the drone: ONNX graphs, test case, engine build script, manifest.
    Export(export::ExportArgs),
    /// Deployment bundles: verify hashes and outputs.
    Bundle(export::BundleArgs),
    /// Print a dataset's label distributions (d, speed, c) and per-sequence ranges.
    Stats(stats::StatsArgs),
    /// The learned-perception recipe in one resumable command: gen, train, DAgger rounds on
    /// tuning worlds (fly --record + fine-tune), eval, export.
    Recipe(recipe::RecipeArgs),
    /// Every speed figure in one run (generation, training, encoder, import), JSON with anchors.
    Bench(bench::BenchArgs),
    /// Run gen or fly as a Slurm job array (one task per shard) and its merge job.
    Slurm(slurm::SlurmArgs),
}

impl Cli {
    /// Whether the command flies closed-loop flights (`fly`, and `recipe`'s fly steps), which
    /// render on their own threads.
    pub fn flies(&self) -> bool {
        matches!(self.command, Command::Fly(_) | Command::Recipe(_))
    }
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Gen(args) => generate::run(args),
        Command::World(args) => world::run(&args),
        Command::Merge(args) => merge::run(&args),
        Command::Convert(args) => convert::run(&args),
        Command::Import(args) => import::run(&args),
        Command::Stats(args) => stats::run(&args),
        Command::Augment(args) => augment::run(&args),
        Command::Encode(args) => encode::encode(&args),
        Command::Features(args) => encode::features(&args),
        Command::Nmpc(args) => nmpc::run_cmd(&args),
        Command::Fly(args) => fly::run(&args),
        Command::Inspect(args) => inspect::run(&args),
        Command::Train(args) => train::train(&args),
        Command::Eval(args) => train::eval(&args),
        Command::Ablate(args) => train::ablate(&args),
        Command::Export(args) => export::export(&args),
        Command::Bundle(args) => export::bundle(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Recipe(args) => recipe::run(&args),
        Command::Slurm(args) => slurm::run(&args),
    }
}

/// A command line's settings checked by the command's own validation, without running it: the
/// recipe checks every step before the first runs (one source of truth for each range).
pub fn check(cli: &Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Gen(args) => generate::check(args),
        Command::Fly(args) => fly::check(args).map(|_| ()),
        Command::Train(args) => train::check(args),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod docs_check;

#[cfg(test)]
mod tests {
    use clap::CommandFactory as _;

    /// Every flag and positional of every subcommand, with what is missing from its help.
    fn undocumented(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for arg in cmd.get_arguments() {
            let id = arg.get_id().as_str();
            if id == "help" || id == "version" {
                continue;
            }
            if arg
                .get_help()
                .is_none_or(|h| h.to_string().trim().is_empty())
            {
                out.push(format!("{path} {id}: no description"));
            }
            let takes_value = arg.get_num_args().is_some_and(|n| n.takes_values());
            if takes_value && !arg.get_possible_values().is_empty() {
                let help = arg.get_help().map(ToString::to_string).unwrap_or_default();
                let listed = arg.is_hide_possible_values_set();
                if listed {
                    out.push(format!("{path} {id}: choices hidden ({help})"));
                }
            }
        }
        let subcommands: Vec<_> = cmd.get_subcommands().collect();
        if subcommands.is_empty() || cmd.is_args_conflicts_with_subcommands_set() {
            let example = cmd
                .get_after_help()
                .is_some_and(|h| h.to_string().contains("Example"));
            if !example && !path.is_empty() {
                out.push(format!("{path}: no example"));
            }
        }
        for sub in subcommands {
            if sub.get_name() == "help" {
                continue;
            }
            undocumented(sub, &format!("{path} {}", sub.get_name()), out);
        }
    }

    #[test]
    fn every_flag_has_a_description_and_every_command_an_example() {
        let mut missing = Vec::new();
        undocumented(&super::Cli::command(), "", &mut missing);
        assert!(missing.is_empty(), "{}", missing.join("\n"));
    }
}

#[cfg(test)]
mod fuzz {
    use clap::{CommandFactory as _, Parser as _};
    use proptest::prelude::*;

    /// Every subcommand name and long flag of the CLI, and values that stress their parsers.
    fn vocabulary() -> Vec<String> {
        fn walk(cmd: &clap::Command, out: &mut Vec<String>) {
            out.push(cmd.get_name().to_string());
            for arg in cmd.get_arguments() {
                if let Some(long) = arg.get_long() {
                    out.push(format!("--{long}"));
                }
            }
            for sub in cmd.get_subcommands() {
                walk(sub, out);
            }
        }
        let mut words = Vec::new();
        walk(&super::Cli::command(), &mut words);
        words.extend(
            [
                "0",
                "-1",
                "1",
                "nan",
                "inf",
                "1e999",
                "1e-46",
                "x",
                "../a",
                "",
                "3/2",
                "0/0",
                "1/0",
                "10..5",
                "5..",
                "64x96",
                "0x14",
                "1,2",
                "history=1",
                "=",
                "a=b",
            ]
            .map(String::from),
        );
        words.sort();
        words.dedup();
        words
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]

        /// Random command lines over the CLI's own words: a parse result or a clap error, never
        /// a panic (clap's debug checks of the command definitions run too).
        #[test]
        fn the_argument_parser_never_panics(
            sub in any::<prop::sample::Index>(),
            picks in prop::collection::vec(any::<prop::sample::Index>(), 0..10),
        ) {
            let words = vocabulary();
            let command = super::Cli::command();
            let subs: Vec<&str> = command.get_subcommands().map(clap::Command::get_name).collect();
            let mut argv = vec!["depthgen".to_string(), subs[sub.index(subs.len())].to_string()];
            argv.extend(picks.iter().map(|i| words[i.index(words.len())].clone()));
            let _ = super::Cli::try_parse_from(argv);
        }
    }
}
