use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use depthgen_datasets::Manifest;
use depthgen_datasets::manifest::{Histogram, SequenceStats};

/// Print the label distributions of a dataset.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen stats data/demo\n  depthgen stats data/demo --json | jq .distance_m"
)]
pub struct StatsArgs {
    /// Dataset folder (with manifest.json).
    dir: PathBuf,
    /// One JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

fn table(name: &str, unit: &str, h: &Histogram) -> anyhow::Result<()> {
    let total = h.total().max(1) as f64;
    outln!("{name} ({unit}), {} frames", h.total());
    for (i, count) in h.counts.iter().enumerate() {
        let hi = h
            .edges
            .get(i + 1)
            .map_or_else(|| "...".to_string(), |e| format!("{e:.2}"));
        let share = *count as f64 / total;
        let bar = "#".repeat((share * 50.0).round() as usize);
        outln!(
            "  {:>6.2} - {hi:>6}  {count:>8}  {:>5.1}%  {bar}",
            h.edges[i],
            share * 100.0
        );
    }
    Ok(())
}

pub fn run(args: &StatsArgs) -> anyhow::Result<()> {
    let path = args.dir.join("manifest.json");
    let m = Manifest::read(&path).with_context(|| format!("reading {}", path.display()))?;
    // Statistics of the files themselves (each checked against the manifest's size, hash and
    // frame count), not the manifest's copy of them.
    let mut per_file = Vec::with_capacity(m.sequences.len());
    let mut all = SequenceStats::new();
    for entry in &m.sequences {
        let reader = entry.open_verified(&args.dir)?;
        let stats = SequenceStats::from_sequence(&reader)?;
        all.merge(&stats);
        per_file.push(stats);
    }
    let s = &all;
    if args.json {
        let per_sequence: Vec<_> = m
            .sequences
            .iter()
            .zip(&per_file)
            .map(|(e, fs)| {
                serde_json::json!({
                    "index": e.record.index, "family": e.record.family, "frames": e.record.frames,
                    "split": e.split, "ended_by_contact": e.record.ended_by_contact,
                    "d_min_m": fs.distance_min_m, "d_max_m": fs.distance_max_m,
                    "c_max": fs.collision_probability_max, "speed_max_mps": fs.speed_max_mps,
                })
            })
            .collect();
        let out = serde_json::json!({
            "distance_m": s.distance_m, "speed_mps": s.speed_mps,
            "collision_probability": s.collision_probability, "clearance_m": s.clearance_m,
            "sequences": per_sequence,
        });
        outln!("{out}");
        return Ok(());
    }
    outln!(
        "{}: {} sequences, {} frames",
        args.dir.display(),
        m.sequences.len(),
        s.distance_m.total()
    );
    table("d: minimum depth in the corridor", "m", &s.distance_m)?;
    table("forward speed", "m/s", &s.speed_mps)?;
    table("c: collision probability", "-", &s.collision_probability)?;
    table("clearance: camera to nearest surface", "m", &s.clearance_m)?;
    outln!("per sequence:");
    outln!(
        "  {:>5} {:>10} {:>6} {:>6} {:>8} {:>8} {:>6} {:>9} contact",
        "index",
        "family",
        "split",
        "frames",
        "d_min",
        "d_max",
        "c_max",
        "speed_max"
    );
    for (e, fs) in m.sequences.iter().zip(&per_file) {
        let r = &e.record;
        outln!(
            "  {:>5} {:>10} {:>6} {:>6} {:>8.2} {:>8.2} {:>6.2} {:>9.2} {}",
            r.index,
            r.family,
            format!("{:?}", e.split).to_lowercase(),
            r.frames,
            fs.distance_min_m,
            fs.distance_max_m,
            fs.collision_probability_max,
            fs.speed_max_mps,
            r.contact_geom
                .as_deref()
                .unwrap_or(if r.ended_by_contact { "yes" } else { "-" })
        );
    }
    Ok(())
}
