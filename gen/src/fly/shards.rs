//! `fly --shard I/N` and `depthgen merge` of flight shards: each shard flies the worlds
//! `I, I + N, ...` of every mode into its folder and records its flights in
//! `flights.shard-I-of-N.json`; the merge checks the shards are of one run, copies their
//! per-flight files and writes the report of all flights: `summary.*` and `flights.json` equal
//! one machine's run byte for byte (`timing.json` holds wall-clock figures).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use depthgen_datasets::fsio::write_atomic;
use depthgen_datasets::manifest::Shard;
use serde::{Deserialize, Serialize};

use super::report::{self, Report};
use super::{FlightResult, FlightTiming, FlyConfig, PerceptionMode};
use crate::GenError;

/// One flight of a shard: its mode (index into the run's modes) and world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardFlight {
    pub mode: usize,
    pub world: u32,
    pub result: FlightResult,
    pub timing: FlightTiming,
}

/// `flights.shard-I-of-N.json`: the run a shard belongs to and its flights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightShard {
    pub shard: Shard,
    pub seed: u64,
    pub worlds: u32,
    pub modes: Vec<String>,
    pub config: FlyConfig,
    pub flights: Vec<ShardFlight>,
}

/// The file a shard's flights are recorded in.
pub fn shard_file_name(shard: Shard) -> String {
    format!("flights.shard-{}-of-{}.json", shard.index, shard.count)
}

/// Whether world `w` is flown by `shard` (round robin, as `gen`'s sequences).
pub fn flies(shard: Option<Shard>, w: u32) -> bool {
    shard.is_none_or(|s| s.contains(w))
}

/// Writes the shard record into `out`.
pub fn write_shard(out: &Path, record: &FlightShard) -> Result<(), GenError> {
    let text = serde_json::to_vec_pretty(record).map_err(|e| GenError::Encode(e.to_string()))?;
    write_atomic(&out.join(shard_file_name(record.shard)), &text)?;
    Ok(())
}

fn read_shards(inputs: &[PathBuf]) -> Result<Vec<(PathBuf, FlightShard)>, GenError> {
    let mut shards = Vec::new();
    for dir in inputs {
        let entries = std::fs::read_dir(dir).map_err(|e| GenError::io(dir, e))?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if !(name.starts_with("flights.shard-") && name.ends_with(".json")) {
                continue;
            }
            let path = entry.path();
            let bytes = std::fs::read(&path).map_err(|e| GenError::io(&path, e))?;
            let shard: FlightShard = serde_json::from_slice(&bytes).map_err(|e| {
                GenError::Plan(format!("{}: not a flight shard: {e}", path.display()))
            })?;
            shards.push((dir.clone(), shard));
        }
    }
    if shards.is_empty() {
        return Err(GenError::Plan(
            "merge: no flights.shard-I-of-N.json in the inputs".into(),
        ));
    }
    Ok(shards)
}

/// The shards are of one run (seed, worlds, modes, config, count) and cover every flight once.
fn check_one_run(shards: &[(PathBuf, FlightShard)]) -> Result<(), GenError> {
    let (_, first) = &shards[0];
    for (dir, s) in shards {
        if (s.seed, s.worlds, &s.modes, &s.config, s.shard.count)
            != (
                first.seed,
                first.worlds,
                &first.modes,
                &first.config,
                first.shard.count,
            )
        {
            return Err(GenError::Plan(format!(
                "merge: {} is a shard of another run (seed, worlds, modes, settings or shard count differ from the first input's)",
                dir.display()
            )));
        }
    }
    let mut seen: BTreeMap<(usize, u32), &Path> = BTreeMap::new();
    for (dir, s) in shards {
        for f in &s.flights {
            if let Some(other) = seen.insert((f.mode, f.world), dir) {
                return Err(GenError::Plan(format!(
                    "merge: world {} of {} flown by {} and {}",
                    f.world,
                    s.modes.get(f.mode).map_or("?", String::as_str),
                    other.display(),
                    dir.display()
                )));
            }
        }
    }
    let wanted = first.modes.len() * first.worlds as usize;
    if seen.len() != wanted {
        let missing: Vec<u32> = (0..first.worlds)
            .filter(|w| !seen.contains_key(&(0, *w)))
            .take(8)
            .collect();
        return Err(GenError::Plan(format!(
            "merge: {} of {wanted} flights present (missing worlds {missing:?} ...): a shard is missing or did not finish",
            seen.len()
        )));
    }
    Ok(())
}

/// Copies every per-flight file (the mode folders) of `from` into `to`.
fn copy_flight_files(from: &Path, to: &Path) -> Result<(), GenError> {
    if from == to {
        return Ok(());
    }
    for entry in std::fs::read_dir(from)
        .map_err(|e| GenError::io(from, e))?
        .flatten()
    {
        let path = entry.path();
        if !entry.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let dest = to.join(entry.file_name());
        std::fs::create_dir_all(&dest).map_err(|e| GenError::io(&dest, e))?;
        for file in std::fs::read_dir(&path)
            .map_err(|e| GenError::io(&path, e))?
            .flatten()
        {
            if file.file_type().is_ok_and(|t| t.is_file()) {
                depthgen_datasets::fsio::copy_atomic(&file.path(), &dest.join(file.file_name()))?;
            }
        }
    }
    Ok(())
}

/// Merges the flight shards found in `inputs` into `out`: the report of every flight, in the
/// order one run writes them (mode, then world).
pub fn merge_flight_shards(inputs: &[PathBuf], out: &Path) -> Result<Report, GenError> {
    let shards = read_shards(inputs)?;
    check_one_run(&shards)?;
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    let mut dirs: Vec<&PathBuf> = shards.iter().map(|(d, _)| d).collect();
    dirs.dedup();
    for dir in dirs {
        copy_flight_files(dir, out)?;
    }
    let first = &shards[0].1;
    let modes: Vec<PerceptionMode> = first
        .modes
        .iter()
        .map(|m| m.parse().map_err(GenError::Plan))
        .collect::<Result<_, _>>()?;
    let mut flights: Vec<&ShardFlight> = shards.iter().flat_map(|(_, s)| &s.flights).collect();
    flights.sort_by_key(|f| (f.mode, f.world));
    let flights: Vec<(FlightResult, FlightTiming)> = flights
        .into_iter()
        .map(|f| (f.result.clone(), f.timing.clone()))
        .collect();
    report::write_report(
        out,
        &first.config,
        (first.seed, first.worlds),
        &modes,
        &flights,
    )
}

/// `curve.shard-I-of-N.json`: a `fly --curve` shard (every point of the curve flown on the
/// shard's worlds, each point folder holding its flight shard).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurveShard {
    pub shard: Shard,
    /// The curve's key (`spacing`, `speed`), its unit and its values, in order.
    pub key: String,
    pub unit: String,
    pub values: Vec<f64>,
    pub seed: u64,
    pub worlds: u32,
}

impl CurveShard {
    /// The file the curve shard is recorded in.
    pub fn file_name(&self) -> String {
        format!(
            "curve.shard-{}-of-{}.json",
            self.shard.index, self.shard.count
        )
    }

    /// The folder of the point with value `value` (as `fly --curve` names it).
    pub fn point_dir(key: &str, value: f64) -> String {
        format!("{key}-{value}")
    }
}

/// Writes the curve shard record into `out`.
pub fn write_curve_shard(out: &Path, record: &CurveShard) -> Result<(), GenError> {
    let text = serde_json::to_vec_pretty(record).map_err(|e| GenError::Encode(e.to_string()))?;
    write_atomic(&out.join(record.file_name()), &text)?;
    Ok(())
}

/// Whether `dir` holds a `fly --curve --shard` record.
pub fn holds_curve_shard(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("curve.shard-") && name.ends_with(".json")
        })
    })
}

fn read_curve_shards(inputs: &[PathBuf]) -> Result<Vec<CurveShard>, GenError> {
    let mut shards = Vec::new();
    for dir in inputs {
        let entries = std::fs::read_dir(dir).map_err(|e| GenError::io(dir, e))?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if !(name.starts_with("curve.shard-") && name.ends_with(".json")) {
                continue;
            }
            let path = entry.path();
            let bytes = std::fs::read(&path).map_err(|e| GenError::io(&path, e))?;
            let shard: CurveShard = serde_json::from_slice(&bytes).map_err(|e| {
                GenError::Plan(format!("{}: not a curve shard: {e}", path.display()))
            })?;
            shards.push(shard);
        }
    }
    let Some(first) = shards.first() else {
        return Err(GenError::Plan(
            "merge: no curve.shard-I-of-N.json in the inputs".into(),
        ));
    };
    let same = |s: &CurveShard| {
        (&s.key, &s.unit, &s.values, s.seed, s.worlds, s.shard.count)
            == (
                &first.key,
                &first.unit,
                &first.values,
                first.seed,
                first.worlds,
                first.shard.count,
            )
    };
    if let Some(other) = shards.iter().find(|s| !same(s)) {
        return Err(GenError::Plan(format!(
            "merge: curve shard {} of {} is of another curve (key, values, seed, worlds or shard count differ)",
            other.shard.index, other.shard.count
        )));
    }
    Ok(shards)
}

/// Merges `fly --curve --shard` outputs: each point's flight shards into `out/KEY-VALUE` (as
/// [`merge_flight_shards`]), then the curve files; returns the curve's markdown.
pub fn merge_curve_shards(inputs: &[PathBuf], out: &Path) -> Result<String, GenError> {
    let shards = read_curve_shards(inputs)?;
    let first = shards[0].clone();
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    let mut points = Vec::with_capacity(first.values.len());
    for &value in &first.values {
        let name = CurveShard::point_dir(&first.key, value);
        let point_inputs: Vec<PathBuf> = inputs.iter().map(|i| i.join(&name)).collect();
        let point = out.join(&name);
        merge_flight_shards(&point_inputs, &point)?;
        let path = point.join("summary.json");
        let bytes = std::fs::read(&path).map_err(|e| GenError::io(&path, e))?;
        let summary: serde_json::Value = serde_json::from_slice(&bytes)
            .map_err(|e| GenError::Plan(format!("{}: {e}", path.display())))?;
        points.push(report::CurvePoint::from_summary(value, &summary));
    }
    report::write_curve(
        out,
        (&first.key, &first.unit),
        (first.seed, first.worlds),
        &points,
    )
}

/// `sweep.shard-I-of-N.json`: a `fly --sweep` shard (every value flown on the shard's tuning
/// worlds) with its flights by value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepShard {
    pub shard: Shard,
    pub key: String,
    pub values: Vec<f64>,
    pub tuning_seed: u64,
    pub worlds: u32,
    pub mode: String,
    /// The swept config of the first value (the others differ in the key only).
    pub config: FlyConfig,
    /// Per value (in order), the shard's flights: (world, result).
    pub flights: Vec<Vec<(u32, FlightResult)>>,
}

impl SweepShard {
    pub fn file_name(&self) -> String {
        format!(
            "sweep.shard-{}-of-{}.json",
            self.shard.index, self.shard.count
        )
    }
}

/// Writes the sweep shard record into `out`.
pub fn write_sweep_shard(out: &Path, record: &SweepShard) -> Result<(), GenError> {
    let text = serde_json::to_vec_pretty(record).map_err(|e| GenError::Encode(e.to_string()))?;
    write_atomic(&out.join(record.file_name()), &text)?;
    Ok(())
}

/// Whether `dir` holds a `fly --sweep --shard` record.
pub fn holds_sweep_shard(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("sweep.shard-") && name.ends_with(".json")
        })
    })
}

/// One value's line of `sweep.jsonl` (as `fly --sweep` prints it) from its flights in world
/// order, with its success and collision counts.
pub fn sweep_line(
    key: &str,
    value: f64,
    tuning_seed: u64,
    mode: &str,
    results: &[&FlightResult],
) -> (serde_json::Value, usize, usize) {
    let s = report::mode_summary(mode, results);
    let succ = s["success"]["count"].as_u64().unwrap_or(0) as usize;
    let coll = s["collision"]["count"].as_u64().unwrap_or(0) as usize;
    let line = serde_json::json!({ "sweep": key, "value": value, "tuning_seed": tuning_seed, "summary": s });
    (line, succ, coll)
}

/// A sweep's `sweep.jsonl` lines and its best value (most successes, then fewest collisions,
/// the first on a tie), as values are added in order: one run and a merge of shards alike.
#[derive(Debug, Default)]
pub struct SweepTally {
    pub lines: String,
    best: Option<(usize, usize, f64)>,
}

impl SweepTally {
    /// Adds `value`'s flights (world order); its line.
    pub fn add(
        &mut self,
        (key, value): (&str, f64),
        tuning_seed: u64,
        mode: &str,
        results: &[&FlightResult],
    ) -> Result<String, GenError> {
        let (line, succ, coll) = sweep_line(key, value, tuning_seed, mode, results);
        let line = serde_json::to_string(&line).map_err(|e| GenError::Encode(e.to_string()))?;
        self.lines.push_str(&line);
        self.lines.push('\n');
        if self
            .best
            .is_none_or(|(bs, bc, _)| succ > bs || (succ == bs && coll < bc))
        {
            self.best = Some((succ, coll, value));
        }
        Ok(line)
    }

    /// `{"best":{KEY:V,"success":S,"collision":C,"of":WORLDS}}`, empty before any value.
    pub fn best_line(&self, key: &str, worlds: u32) -> String {
        self.best.map_or_else(String::new, |(s, c, v)| {
            format!(
                "{{\"best\":{{\"{key}\":{v},\"success\":{s},\"collision\":{c},\"of\":{worlds}}}}}"
            )
        })
    }
}

fn read_sweep_shards(inputs: &[PathBuf]) -> Result<Vec<SweepShard>, GenError> {
    let mut shards = Vec::new();
    for dir in inputs {
        let entries = std::fs::read_dir(dir).map_err(|e| GenError::io(dir, e))?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if !(name.starts_with("sweep.shard-") && name.ends_with(".json")) {
                continue;
            }
            let path = entry.path();
            let bytes = std::fs::read(&path).map_err(|e| GenError::io(&path, e))?;
            shards.push(serde_json::from_slice::<SweepShard>(&bytes).map_err(|e| {
                GenError::Plan(format!("{}: not a sweep shard: {e}", path.display()))
            })?);
        }
    }
    if shards.is_empty() {
        return Err(GenError::Plan(
            "merge: no sweep.shard-I-of-N.json in the inputs".into(),
        ));
    }
    Ok(shards)
}

/// Merges `fly --sweep --shard` records into `out/sweep.jsonl`, equal to one run's; returns its
/// lines and the best value's line.
pub fn merge_sweep_shards(inputs: &[PathBuf], out: &Path) -> Result<(String, String), GenError> {
    let shards = read_sweep_shards(inputs)?;
    let first = &shards[0];
    fn key_of(s: &SweepShard) -> (&String, &Vec<f64>, u64, u32, &String, &FlyConfig, u32) {
        (
            &s.key,
            &s.values,
            s.tuning_seed,
            s.worlds,
            &s.mode,
            &s.config,
            s.shard.count,
        )
    }
    if let Some(other) = shards.iter().find(|s| key_of(s) != key_of(first)) {
        return Err(GenError::Plan(format!(
            "merge: sweep shard {} of {} is of another sweep (key, values, worlds, mode, settings or count differ)",
            other.shard.index, other.shard.count
        )));
    }
    let mut tally = SweepTally::default();
    for (k, &value) in first.values.iter().enumerate() {
        let mut flights: Vec<&(u32, FlightResult)> = shards
            .iter()
            .flat_map(|s| s.flights.get(k).into_iter().flatten())
            .collect();
        flights.sort_by_key(|(w, _)| *w);
        let worlds: Vec<u32> = flights.iter().map(|(w, _)| *w).collect();
        if worlds != (0..first.worlds).collect::<Vec<_>>() {
            let missing: Vec<u32> = (0..first.worlds)
                .filter(|w| !worlds.contains(w))
                .take(8)
                .collect();
            return Err(GenError::Plan(format!(
                "merge: the sweep's {}={value} has {} of {} flights (missing worlds {missing:?}): a shard is missing, twice, or did not finish",
                first.key,
                worlds.len(),
                first.worlds
            )));
        }
        let results: Vec<&FlightResult> = flights.iter().map(|(_, r)| r).collect();
        tally.add(
            (&first.key, value),
            first.tuning_seed,
            &first.mode,
            &results,
        )?;
    }
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    write_atomic(&out.join("sweep.jsonl"), tally.lines.as_bytes())?;
    let best = tally.best_line(&first.key, first.worlds);
    Ok((tally.lines, best))
}
