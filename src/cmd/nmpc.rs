use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Subcommand};
use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::nmpc::scenario::{Scenario, run, to_csv};

/// The NMPC controller: closed-loop simulations against the acados reference.
#[derive(Debug, Args)]
pub struct NmpcArgs {
    #[command(subcommand)]
    command: NmpcCommand,
}

#[derive(Debug, Subcommand)]
enum NmpcCommand {
    /// Run a closed-loop scenario (JSON: x0, reference, optional obstacles) and write its CSV.
    #[command(
        after_help = "Example:\n  depthgen nmpc sim --scenario deploy/tests/fixtures/nmpc/step.json --out step.csv\n  depthgen nmpc sim --scenario deploy/tests/fixtures/nmpc/pole.json --out pole.csv   # collision term\n\nScenario fields and the acados reference CSVs: deploy/tests/fixtures/nmpc/README.md"
    )]
    Sim(SimArgs),
}

#[derive(Debug, Args)]
struct SimArgs {
    /// Scenario JSON.
    #[arg(long)]
    scenario: PathBuf,
    /// Output CSV (t, state, applied input, solve_us per control step).
    #[arg(long)]
    out: PathBuf,
    /// NMPC config as JSON (weights, horizon, bounds); the acados-equivalent defaults otherwise.
    #[arg(long)]
    config: Option<PathBuf>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = (p / 100.0 * (sorted.len() - 1) as f64).clamp(0.0, (sorted.len() - 1) as f64);
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (rank - lo as f64)
}

pub fn run_cmd(args: &NmpcArgs) -> anyhow::Result<()> {
    let NmpcCommand::Sim(sim) = &args.command;
    let text = std::fs::read_to_string(&sim.scenario)
        .with_context(|| format!("reading {}", sim.scenario.display()))?;
    let scenario = Scenario::from_json(&text, &sim.scenario.display().to_string())?;
    let cfg: NmpcConfig = match &sim.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?
        }
        None => NmpcConfig::default(),
    };
    let rows = run(&cfg, &scenario).with_context(|| format!("scenario {}", scenario.name))?;
    depthgen_datasets::fsio::write_atomic(&sim.out, to_csv(&rows).as_bytes())?;
    let mut times: Vec<f64> = rows.iter().map(|r| r.solve_us).collect();
    times.sort_by(f64::total_cmp);
    let mut iters: Vec<usize> = rows.iter().map(|r| r.qp_iterations).collect();
    iters.sort_unstable();
    let last = rows.last().context("no steps")?;
    let (p_ref, _) = scenario.reference.at(last.t);
    let final_err = (0..3)
        .map(|i| (last.x[i] - p_ref[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    let line = serde_json::json!({
        "scenario": scenario.name,
        "solver": "depthgen",
        "steps": rows.len(),
        "median_solve_us": (percentile(&times, 50.0) * 1000.0).round() / 1000.0,
        "p99_solve_us": (percentile(&times, 99.0) * 1000.0).round() / 1000.0,
        "max_solve_us": (times[times.len() - 1] * 1000.0).round() / 1000.0,
        "final_pos_err": final_err,
        "qp_iter_median": iters[iters.len() / 2],
        "qp_iter_max": iters[iters.len() - 1],
        "csv": sim.out.display().to_string(),
    });
    outln!("{line}");
    Ok(())
}
