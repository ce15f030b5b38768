//! The report of a set of flights: per-mode rates with Wilson intervals, means, the summary
//! table and chart, solve-time percentiles; written into the output folder.

use std::collections::BTreeMap;
use std::path::Path;

use depthgen_datasets::fsio::write_atomic;
use depthgen_deploy::collision::risk::GridRisk;
use depthgen_plot as plot;

use super::{FlightResult, FlightTiming, FlyConfig, Outcome, PassableWorlds, PerceptionMode};
use crate::GenError;

/// Wilson score interval (95%) of k successes in n trials.
pub fn wilson_interval(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Per-mode counts, rates with Wilson intervals and means (a `summary.json` entry).
pub fn mode_summary(mode: &str, flights: &[&FlightResult]) -> serde_json::Value {
    let n = flights.len();
    let count = |o: Outcome| flights.iter().filter(|f| f.outcome == o).count();
    let rate = |k: usize| {
        let (lo, hi) = wilson_interval(k, n);
        serde_json::json!({ "count": k, "rate": k as f64 / n.max(1) as f64, "wilson95": [lo, hi] })
    };
    let mean = |f: &dyn Fn(&FlightResult) -> f64| {
        flights.iter().map(|r| f(r)).sum::<f64>() / n.max(1) as f64
    };
    let short: u32 = flights.iter().map(|f| f.grid_short_frames).sum();
    let frames: u32 = flights.iter().map(|f| f.grid_frames).sum();
    let short_m = flights
        .iter()
        .map(|f| f.grid_short_mean_m * f64::from(f.grid_short_frames))
        .sum::<f64>()
        / f64::from(short.max(1));
    let mut summary = serde_json::json!({
        "perception": mode,
        "flights": n,
        "success": rate(count(Outcome::Success)),
        "collision": rate(count(Outcome::Collision)),
        "timeout": rate(count(Outcome::Timeout)),
        "mean_time_s": mean(&|f| f.time_s),
        "mean_path_length_m": mean(&|f| f.path_length_m),
        "mean_speed_mps": mean(&|f| f.mean_speed_mps),
        "max_speed_mps": flights.iter().map(|f| f.max_speed_mps).fold(0.0, f64::max),
        "mean_min_clearance_m": mean(&|f| f.min_clearance_m),
        // null where a flight's link did not carry c (PX4): never a 0 that looks measured.
        "mean_c": flights.iter().map(|f| f.mean_c).sum::<Option<f64>>().map(|s| s / n.max(1) as f64),
        "max_c": flights.iter().map(|f| f.max_c).try_fold(0.0, |m: f64, c| c.map(|c| m.max(c))),
        "oracle_grid_short_of_exact": { "frames": short, "of": frames, "mean_shortfall_m": short_m },
    });
    if let Some(risk) = learned_grid_risk(flights) {
        summary["learned_grid_vs_oracle"] = serde_json::json!(risk.summary());
    }
    summary
}

/// The model's missed obstacles and phantoms over all flights of a `run:` mode; `None` for the
/// modes without a model.
fn learned_grid_risk(flights: &[&FlightResult]) -> Option<GridRisk> {
    let mut total: Option<GridRisk> = None;
    for risk in flights.iter().filter_map(|f| f.learned_grid.as_ref()) {
        total.get_or_insert_with(GridRisk::default).merge(risk);
    }
    total
}

/// `summary.png`: success, collision and timeout rates per mode with their 95% Wilson intervals.
fn save_rates_chart(
    path: &Path,
    summaries: &[serde_json::Value],
    worlds: u32,
) -> Result<(), GenError> {
    let outcomes = [
        ("success", plot::GREEN),
        ("collision", plot::RED),
        ("timeout", plot::ORANGE),
    ];
    let values = summaries
        .iter()
        .map(|s| {
            outcomes
                .iter()
                .map(|(o, _)| {
                    let r = &s[*o];
                    let interval = |i: usize| r["wilson95"][i].as_f64().unwrap_or(f64::NAN);
                    (
                        r["rate"].as_f64().unwrap_or(f64::NAN),
                        interval(0),
                        interval(1),
                    )
                })
                .collect()
        })
        .collect();
    let chart = plot::RateChart {
        title: format!("outcomes per perception mode, {worlds} worlds each (95% Wilson intervals)"),
        y_label: "flights".into(),
        categories: summaries
            .iter()
            .map(|s| s["perception"].as_str().unwrap_or("?").to_string())
            .collect(),
        groups: outcomes
            .iter()
            .map(|(o, c)| ((*o).to_string(), *c))
            .collect(),
        values,
    };
    let layout = plot::Layout {
        panel_width: (260 + 160 * summaries.len() as u32).min(1600),
        panel_height: 380,
        columns: 1,
    };
    plot::save_png(path, &[plot::Panel::Rates(chart)], &layout)?;
    Ok(())
}

/// The `p`-th percentile of sorted values, nearest rank (0 when empty).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// `summary.md`: the settings in the title, one table row per mode.
fn summary_md(
    cfg: &FlyConfig,
    (seed, worlds): (u64, u32),
    modes: &[serde_json::Value],
    passable: Option<PassableWorlds>,
) -> String {
    let mut s = summary_title(cfg, (seed, worlds));
    s.push_str("\n\n");
    s.push_str("| perception | success | collision | timeout | mean time s | mean speed m/s | mean min clearance m | max c | grid short of exact |\n|---|---|---|---|---|---|---|---|---|\n");
    for m in modes {
        s.push_str(&summary_row(m));
    }
    s.push_str(&learned_grid_md(modes));
    if let Some(p) = passable {
        s.push_str(&format!(
            "\nPassable: {} of {} worlds have a path at flight altitude keeping {} m (the drone's radius) from every surface: the ceiling of any controller's success.\n",
            p.passable, p.of, p.clearance_m
        ));
    }
    s.push_str("\nRates: count (rate, 95% Wilson interval). Clearance: body centre to the nearest surface (contact below ~0.3 m). Grid short of exact: camera frames where the oracle grid's corridor distance was more than 5 cm below the exact one.\n");
    s
}

/// The summary's title: the world set and every setting that is not off.
fn summary_title(cfg: &FlyConfig, (seed, worlds): (u64, u32)) -> String {
    let mut s = format!(
        "# depthgen fly: {} worlds, family {}, spacing {} m, speed {} m/s, seed {}, Q_c {}, reference lead {} s",
        worlds,
        cfg.family.name(),
        cfg.forest.spacing_m,
        cfg.speed_mps,
        seed,
        cfg.nmpc.collision.weight,
        cfg.reference_lead_s
    );
    if !cfg.reference_yaw.is_world_x() {
        let yaw = serde_json::to_value(cfg.reference_yaw).unwrap_or_default();
        s.push_str(&format!(", reference yaw {}", yaw.as_str().unwrap_or("?")));
    }
    if cfg.reference_lateral_slack_m > 0.0 {
        s.push_str(&format!(
            ", lateral slack {} m",
            cfg.reference_lateral_slack_m
        ));
    }
    if cfg.memory_s > 0.0 {
        s.push_str(&format!(", obstacle memory {} s", cfg.memory_s));
    }
    let g = &cfg.speed_governor;
    if !g.is_off() {
        s.push_str(&format!(
            ", speed governor: headway {} s, down to {} m/s within {} m of the path",
            g.headway_s, g.min_speed_mps, g.corridor_half_m
        ));
    }
    if cfg.speed_bound_ratio > 0.0 {
        s.push_str(&format!(
            ", speed bound {} x the mission speed",
            cfg.speed_bound_ratio
        ));
    }
    let view = &cfg.nmpc.view;
    if view.weight > 0.0 {
        s.push_str(&format!(
            ", view Q_v {} within {} deg",
            view.weight, view.half_angle_deg
        ));
    }
    let clearance = &cfg.nmpc.clearance;
    if clearance.weight > 0.0 {
        s.push_str(&format!(
            ", clearance Q_d {} within {} m (memory {} s",
            clearance.weight, clearance.radius_m, cfg.clearance_memory_s
        ));
        if cfg.clearance_merge_m > 0.0 && cfg.clearance_memory_s > 0.0 {
            s.push_str(&format!(", merged per {} m", cfg.clearance_merge_m));
        }
        if clearance.brake_gradient && !clearance.heading_gradient {
            s.push_str(", braking");
        }
        s.push(')');
    }
    let escape = &cfg.escape;
    if escape.is_on() {
        s.push_str(&format!(
            ", escape aim {} m when under {} m free",
            escape.aim_m, escape.open_m
        ));
    }
    let planner = &cfg.planner;
    if planner.is_on() {
        s.push_str(&format!(
            ", gap planner {} m ahead ({})",
            planner.horizon_m,
            if planner.arcs { "arcs" } else { "A* cell path" }
        ));
    }
    s
}

/// One mode's row of the summary table.
fn summary_row(m: &serde_json::Value) -> String {
    let g = &m["oracle_grid_short_of_exact"];
    format!(
        "| {} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {} | {}/{} frames, {:.2} m |\n",
        m["perception"].as_str().unwrap_or(""),
        rate_cell(m, "success"),
        rate_cell(m, "collision"),
        rate_cell(m, "timeout"),
        m["mean_time_s"].as_f64().unwrap_or(0.0),
        m["mean_speed_mps"].as_f64().unwrap_or(0.0),
        m["mean_min_clearance_m"].as_f64().unwrap_or(0.0),
        m["max_c"].as_f64().map_or_else(
            || "n/a (the PX4 link does not carry c)".to_string(),
            |c| format!("{c:.2}")
        ),
        g["frames"],
        g["of"],
        g["mean_shortfall_m"].as_f64().unwrap_or(0.0),
    )
}

/// The `run:` modes' grid errors in the corridor cells (nothing when no mode has a model).
fn learned_grid_md(modes: &[serde_json::Value]) -> String {
    let mut s = String::new();
    for m in modes {
        let r = &m["learned_grid_vs_oracle"];
        if r.is_null() {
            continue;
        }
        if s.is_empty() {
            s.push_str("\n| learned grid vs oracle | corridor cells | missed | missed, true 0-1 / 1-2 / 2-5 / 5-10 m | missed 0-1 m, view near <= 10 / 25 / 50 / 100% | phantom | phantom, predicted 0-1 / 1-2 / 2-5 / 5-10 m |\n|---|---|---|---|---|---|---|\n");
        }
        let pct = |v: &serde_json::Value| format!("{:.1}%", v.as_f64().unwrap_or(0.0) * 100.0);
        let bands = |k: &str| {
            let list = r[k].as_array().map(Vec::as_slice).unwrap_or(&[]);
            list.iter()
                .map(|b| pct(&b["rate"]))
                .collect::<Vec<_>>()
                .join(" / ")
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            m["perception"].as_str().unwrap_or(""),
            r["corridor_cells"],
            pct(&r["missed_rate"]),
            bands("missed_by_true_depth"),
            bands("near_missed_by_view_fill"),
            pct(&r["phantom_rate"]),
            bands("phantom_by_predicted_depth"),
        ));
    }
    if !s.is_empty() {
        s.push_str("\nMissed: a corridor cell predicted beyond its oracle depth by more than max(0.5 m, 50%); phantom: the mirror image (predicted short of it by as much). View near: the share of the frame's cells truly under 1 m (a thin pole up to 10%, a face filling the view above 50%).\n");
    }
    s
}

/// `timing.json`: solve and state-to-command percentiles, simulated s per wall s, and the flight
/// threads' CPU time beside their wall clock, per mode.
fn timing_json(flights: &[(FlightResult, FlightTiming)]) -> serde_json::Value {
    #[derive(Default)]
    struct Times {
        solve: Vec<f64>,
        link: Vec<f64>,
        perception: Vec<f64>,
        sim_s: f64,
        wall_s: f64,
        cpu_s: f64,
    }
    let mut per_mode: BTreeMap<String, Times> = BTreeMap::new();
    for (r, t) in flights {
        let e = per_mode.entry(r.perception.clone()).or_default();
        e.solve.extend_from_slice(&t.solve_us);
        e.link.extend_from_slice(&t.link_us);
        e.perception.extend_from_slice(&t.perception_us);
        e.sim_s += t.sim_s;
        e.wall_s += t.wall_s;
        e.cpu_s += t.cpu_s;
    }
    let modes: Vec<_> = per_mode
        .into_iter()
        .map(|(mode, mut t)| {
            for v in [&mut t.solve, &mut t.link, &mut t.perception] {
                v.sort_by(f64::total_cmp);
            }
            let mut line = serde_json::json!({
                "perception": mode,
                "solve_us_median": percentile(&t.solve, 50.0),
                "solve_us_p99": percentile(&t.solve, 99.0),
                "state_to_command_us_median": percentile(&t.link, 50.0),
                "state_to_command_us_p99": percentile(&t.link, 99.0),
                "control_steps": t.solve.len(),
                "sim_s_per_wall_s": t.sim_s / t.wall_s.max(1e-9),
                "flight_wall_s": t.wall_s,
                // Below 1: the flights' threads waited for a core (other tenants, steal time).
                "flight_cpu_s_per_wall_s": t.cpu_s / t.wall_s.max(1e-9),
            });
            if !t.perception.is_empty() {
                line["model_ms_per_frame_median"] = (percentile(&t.perception, 50.0) / 1e3).into();
                line["model_ms_per_frame_p99"] = (percentile(&t.perception, 99.0) / 1e3).into();
            }
            line
        })
        .collect();
    serde_json::json!({ "modes": modes })
}

/// What a report tells the terminal: the summary table and the timing line.
#[derive(Debug, Clone)]
pub struct Report {
    pub summary_md: String,
    pub timing: serde_json::Value,
}

fn json_text(value: &serde_json::Value, pretty: bool) -> Result<String, GenError> {
    let text = match pretty {
        true => serde_json::to_string_pretty(value),
        false => serde_json::to_string(value),
    };
    text.map_err(|e| GenError::Encode(e.to_string()))
}

/// Per-mode summaries of `flights`, in the order of `modes`.
pub fn mode_summaries(
    modes: &[PerceptionMode],
    flights: &[(FlightResult, FlightTiming)],
) -> Vec<serde_json::Value> {
    modes
        .iter()
        .map(|m| {
            let name = m.name();
            let of: Vec<&FlightResult> = flights
                .iter()
                .map(|(r, _)| r)
                .filter(|r| r.perception == name)
                .collect();
            mode_summary(&name, &of)
        })
        .collect()
}

/// Writes `summary.json`, `summary.md`, `summary.png`, `flights.json` and `timing.json` into
/// `out` for the flights of `modes` on `worlds` worlds of `seed`.
pub fn write_report(
    out: &Path,
    cfg: &FlyConfig,
    (seed, worlds): (u64, u32),
    modes: &[PerceptionMode],
    flights: &[(FlightResult, FlightTiming)],
) -> Result<Report, GenError> {
    let summaries = mode_summaries(modes, flights);
    let world_seeds: Vec<u64> = flights.iter().map(|(r, _)| r.world_seed).collect();
    let passable = super::passable_worlds(cfg, &world_seeds);
    let summary = serde_json::json!({
        "seed": seed,
        "worlds": worlds,
        "passable": passable,
        "config": cfg,
        "versions": { "depthgen": env!("CARGO_PKG_VERSION"), "mujoco": crate::dataset::MUJOCO_VERSION },
        "modes": summaries,
    });
    write_atomic(
        &out.join("summary.json"),
        json_text(&summary, true)?.as_bytes(),
    )?;
    let md = summary_md(cfg, (seed, worlds), &summaries, passable);
    write_atomic(&out.join("summary.md"), md.as_bytes())?;
    save_rates_chart(&out.join("summary.png"), &summaries, worlds)?;
    let mut lines = String::new();
    for (r, _) in flights {
        lines.push_str(&serde_json::to_string(r).map_err(|e| GenError::Encode(e.to_string()))?);
        lines.push('\n');
    }
    write_atomic(&out.join("flights.json"), lines.as_bytes())?;
    let timing = timing_json(flights);
    write_atomic(
        &out.join("timing.json"),
        json_text(&timing, true)?.as_bytes(),
    )?;
    Ok(Report {
        summary_md: md,
        timing,
    })
}

/// The metadata every flight's MCAP carries: config, seed and versions.
pub fn flight_metadata(cfg: &FlyConfig, seed: u64) -> Result<BTreeMap<String, String>, GenError> {
    let mut metadata = BTreeMap::new();
    let config = serde_json::to_string(cfg).map_err(|e| GenError::Encode(e.to_string()))?;
    metadata.insert("config".into(), config);
    metadata.insert("seed".into(), seed.to_string());
    metadata.insert("depthgen".into(), env!("CARGO_PKG_VERSION").into());
    metadata.insert("mujoco".into(), crate::dataset::MUJOCO_VERSION.into());
    Ok(metadata)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flight(world: u32, outcome: Outcome, time_s: f64) -> FlightResult {
        FlightResult {
            world,
            world_seed: u64::from(world),
            perception: "oracle".into(),
            outcome,
            contact_geom: None,
            time_s,
            path_length_m: 10.0,
            mean_speed_mps: 2.0,
            max_speed_mps: f64::from(world),
            min_clearance_m: 0.5,
            mean_c: Some(0.1),
            max_c: Some(0.3),
            grid_short_frames: world,
            grid_frames: 10,
            grid_short_mean_m: 0.2,
            learned_grid: None,
        }
    }

    #[test]
    fn mode_summary_counts_rates_and_means_by_hand() {
        let flights = [
            flight(1, Outcome::Success, 6.0),
            flight(2, Outcome::Success, 8.0),
            flight(3, Outcome::Collision, 1.0),
            flight(4, Outcome::Timeout, 9.0),
        ];
        let refs: Vec<&FlightResult> = flights.iter().collect();
        let s = mode_summary("oracle", &refs);
        assert_eq!(s["flights"], 4);
        assert_eq!(s["success"]["count"], 2);
        assert_eq!(s["success"]["rate"], 0.5);
        let (lo, hi) = wilson_interval(2, 4);
        assert_eq!(s["success"]["wilson95"][0], lo);
        assert_eq!(s["success"]["wilson95"][1], hi);
        assert_eq!(s["collision"]["count"], 1);
        assert_eq!(s["timeout"]["count"], 1);
        assert_eq!(s["mean_time_s"], 6.0);
        assert_eq!(s["max_speed_mps"], 4.0);
        let short = &s["oracle_grid_short_of_exact"];
        assert_eq!(
            (short["frames"].as_u64(), short["of"].as_u64()),
            (Some(10), Some(40))
        );
        assert!((short["mean_shortfall_m"].as_f64().unwrap() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn a_run_mode_sums_its_flights_grid_errors_and_other_modes_have_none() {
        let mut risk = GridRisk::default();
        // One near cell predicted far (a miss), one far cell predicted near (a phantom).
        risk.add(&[3.0, 1.0], &[0.5, 8.0], &[0, 1]);
        let mut flights = [
            flight(1, Outcome::Success, 6.0),
            flight(2, Outcome::Collision, 1.0),
        ];
        for f in &mut flights {
            f.perception = "run:m".into();
            f.learned_grid = Some(risk);
        }
        let refs: Vec<&FlightResult> = flights.iter().collect();
        let s = mode_summary("run:m", &refs);
        let r = &s["learned_grid_vs_oracle"];
        assert_eq!(r["corridor_cells"], 4);
        assert_eq!(r["missed_rate"], 0.5);
        assert_eq!(r["missed_by_true_depth"][0]["events"], 2);
        assert_eq!(r["phantom_by_predicted_depth"][1]["rate"], 1.0);
        // Half the (2-cell) view is near: the third view-fill class holds the near miss.
        assert_eq!(r["near_missed_by_view_fill"][2]["events"], 2);
        let md = learned_grid_md(&[s]);
        assert!(
            md.contains("| run:m | 4 | 50.0% | 100.0% / 0.0% / 0.0% / 0.0% | 0.0% / 0.0% / 100.0% / 0.0% | 50.0% |"),
            "{md}"
        );
        let oracle = [flight(1, Outcome::Success, 6.0)];
        let s = mode_summary("oracle", &oracle.iter().collect::<Vec<_>>());
        assert!(s.get("learned_grid_vs_oracle").is_none());
        assert!(learned_grid_md(&[s]).is_empty());
    }

    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<f64> = (0..101).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&[], 50.0), 0.0);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
    }

    #[test]
    fn the_report_names_every_mode_and_keeps_flights_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let modes = [PerceptionMode::Oracle, PerceptionMode::None];
        let mut none = flight(0, Outcome::Collision, 2.0);
        none.perception = "none".into();
        let flights = vec![
            (flight(0, Outcome::Success, 5.0), FlightTiming::default()),
            (none, FlightTiming::default()),
        ];
        let report =
            write_report(dir.path(), &FlyConfig::default(), (7, 1), &modes, &flights).unwrap();
        assert!(report.summary_md.contains("| oracle | 1 (100%"));
        assert!(report.summary_md.contains("| none | 0 (0%"));
        let lines = std::fs::read_to_string(dir.path().join("flights.json")).unwrap();
        assert_eq!(lines.lines().count(), 2);
        assert!(
            lines
                .lines()
                .nth(1)
                .unwrap()
                .contains("\"perception\":\"none\"")
        );
        for f in ["summary.json", "summary.md", "summary.png", "timing.json"] {
            assert!(dir.path().join(f).exists(), "{f}");
        }
    }
}

/// One point of a curve: the swept setting's value, each mode's summary there and how many of
/// its worlds can be passed at all.
#[derive(Debug, Clone)]
pub struct CurvePoint {
    pub value: f64,
    pub modes: Vec<serde_json::Value>,
    pub passable: Option<PassableWorlds>,
    /// The point's flight config (`summary.json`'s), so a later curve drawn beside it can tell
    /// whether its modes flew the same controller.
    pub config: serde_json::Value,
}

impl CurvePoint {
    /// The point of `value` from its folder's `summary.json` (as [`write_report`] writes it).
    pub fn from_summary(value: f64, summary: &serde_json::Value) -> Self {
        Self {
            value,
            modes: summary["modes"].as_array().cloned().unwrap_or_default(),
            passable: serde_json::from_value(summary["passable"].clone()).ok(),
            config: summary["config"].clone(),
        }
    }
}

/// The largest `curve.json` [`read_curve`] takes (a 50-world curve of a few modes is ~100 kB).
pub const MAX_CURVE_JSON_BYTES: u64 = 64 << 20;

/// An earlier `fly --curve` run's `curve.json`, size-checked before it is read.
pub fn read_curve(path: &Path) -> Result<serde_json::Value, GenError> {
    let len = std::fs::metadata(path)
        .map_err(|e| GenError::io(path, e))?
        .len();
    if len > MAX_CURVE_JSON_BYTES {
        return Err(GenError::Merge(format!(
            "{}: {len} bytes, more than a curve.json's {MAX_CURVE_JSON_BYTES}",
            path.display()
        )));
    }
    let bytes = std::fs::read(path).map_err(|e| GenError::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| {
        GenError::Merge(format!(
            "{}: not a curve.json of `fly --curve`: {e}",
            path.display()
        ))
    })
}

/// Whether an earlier curve (`beside`, the `curve.json` at `path`) can be drawn beside this one:
/// the same curve (`key`) on the same worlds (`seed`, `worlds`), with a point at every value of
/// `configs` flown with that value's flight config. Checked before anything is flown.
pub fn check_beside(
    beside: &serde_json::Value,
    path: &Path,
    (key, seed, worlds): (&str, u64, u32),
    configs: &[(f64, serde_json::Value)],
) -> Result<(), GenError> {
    let fail = |reason: String| GenError::Merge(format!("{}: {reason}", path.display()));
    let expected = [
        ("curve", serde_json::json!(key)),
        ("seed", serde_json::json!(seed)),
        ("worlds", serde_json::json!(worlds)),
    ];
    for (field, want) in expected {
        if beside[field] != want {
            return Err(fail(format!(
                "`{field}` is {}, this run's is {want}",
                beside[field]
            )));
        }
    }
    for (value, config) in configs {
        let their = beside_point(beside, *value)
            .ok_or_else(|| fail(format!("no point at {key} {value}")))?;
        if their["config"] != *config {
            return Err(fail(format!(
                "its {key} {value} point was flown with another flight config (or records none): fly its modes again"
            )));
        }
    }
    Ok(())
}

fn beside_point(beside: &serde_json::Value, value: f64) -> Option<&serde_json::Value> {
    beside["points"]
        .as_array()?
        .iter()
        .find(|q| q["value"].as_f64() == Some(value))
}

/// Adds to every point the modes of an earlier curve (`beside`, see [`check_beside`]) that this
/// run did not fly, so a new model is drawn beside curves flown before without flying them
/// again; each of its modes must have flown every world. A mode flown in both is this run's.
pub fn add_beside_modes(
    points: &mut [CurvePoint],
    beside: &serde_json::Value,
    path: &Path,
    (key, seed, worlds): (&str, u64, u32),
) -> Result<(), GenError> {
    let configs: Vec<(f64, serde_json::Value)> =
        points.iter().map(|p| (p.value, p.config.clone())).collect();
    check_beside(beside, path, (key, seed, worlds), &configs)?;
    let fail = |reason: String| GenError::Merge(format!("{}: {reason}", path.display()));
    for point in points.iter_mut() {
        let at = format!("{key} {}", point.value);
        let their =
            beside_point(beside, point.value).ok_or_else(|| fail(format!("no point at {at}")))?;
        for mode in their["modes"].as_array().into_iter().flatten() {
            let name = mode["perception"]
                .as_str()
                .ok_or_else(|| fail(format!("a mode at {at} has no `perception` name")))?;
            if mode["flights"].as_u64() != Some(u64::from(worlds)) {
                return Err(fail(format!(
                    "mode {name} at {at} did not fly {worlds} worlds"
                )));
            }
            if !point
                .modes
                .iter()
                .any(|m| m["perception"].as_str() == Some(name))
            {
                point.modes.push(mode.clone());
            }
        }
    }
    Ok(())
}

const CURVE_COLOURS: [plot::Rgb; 6] = [
    plot::BLUE,
    plot::GREEN,
    plot::RED,
    plot::ORANGE,
    plot::PURPLE,
    plot::GREY,
];

/// `curve.json`, `curve.md` and `curve.png` of a `fly --curve` run: success, collision and timeout
/// per mode against the swept setting (`key`, in `unit`), with 95% Wilson intervals (dashed in
/// the chart). Returns the markdown table.
pub fn write_curve(
    out: &Path,
    (key, unit): (&str, &str),
    (seed, worlds): (u64, u32),
    points: &[CurvePoint],
) -> Result<String, GenError> {
    let json = serde_json::json!({
        "curve": key,
        "unit": unit,
        "seed": seed,
        "worlds": worlds,
        "versions": { "depthgen": env!("CARGO_PKG_VERSION"), "mujoco": crate::dataset::MUJOCO_VERSION },
        "points": points.iter().map(|p| serde_json::json!({"value": p.value, "passable": p.passable, "modes": p.modes, "config": p.config})).collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&json).map_err(|e| GenError::Plan(e.to_string()))?;
    write_atomic(&out.join("curve.json"), text.as_bytes())?;
    let md = curve_markdown((key, unit), (seed, worlds), points);
    write_atomic(&out.join("curve.md"), md.as_bytes())?;
    save_curve_chart(&out.join("curve.png"), (key, unit), worlds, points)?;
    Ok(md)
}

fn rate_cell(s: &serde_json::Value, outcome: &str) -> String {
    let r = &s[outcome];
    let pct = |v: &serde_json::Value| {
        v.as_f64()
            .map_or("?".into(), |x| format!("{:.0}", 100.0 * x))
    };
    format!(
        "{} ({}%, {}-{}%)",
        r["count"],
        pct(&r["rate"]),
        pct(&r["wilson95"][0]),
        pct(&r["wilson95"][1])
    )
}

fn curve_markdown(
    (key, unit): (&str, &str),
    (seed, worlds): (u64, u32),
    points: &[CurvePoint],
) -> String {
    let mut md = format!(
        "# depthgen fly --curve {key}: {worlds} worlds per point, seed {seed}\n\n| {key} ({unit}) | perception | success | collision | timeout |\n|---|---|---|---|---|\n"
    );
    for p in points {
        if let Some(w) = p.passable {
            md.push_str(&format!(
                "| {} | passable (any controller's ceiling) | {} of {} | | |\n",
                p.value, w.passable, w.of
            ));
        }
        for s in &p.modes {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                p.value,
                s["perception"].as_str().unwrap_or("?"),
                rate_cell(s, "success"),
                rate_cell(s, "collision"),
                rate_cell(s, "timeout"),
            ));
        }
    }
    md.push_str("\nRates: count (rate, 95% Wilson interval).\n");
    md
}

/// Success rate per mode against the setting: a solid line per mode, its Wilson interval dashed.
fn save_curve_chart(
    path: &Path,
    (key, unit): (&str, &str),
    worlds: u32,
    points: &[CurvePoint],
) -> Result<(), GenError> {
    let names: Vec<String> = points
        .first()
        .map(|p| {
            p.modes
                .iter()
                .map(|s| s["perception"].as_str().unwrap_or("?").to_string())
                .collect()
        })
        .unwrap_or_default();
    let mut series = Vec::new();
    for (m, name) in names.iter().enumerate() {
        let colour = CURVE_COLOURS[m % CURVE_COLOURS.len()];
        let at = |f: &dyn Fn(&serde_json::Value) -> Option<f64>| -> Vec<(f64, f64)> {
            points
                .iter()
                .map(|p| {
                    (
                        p.value,
                        p.modes
                            .get(m)
                            .and_then(|s| f(&s["success"]))
                            .unwrap_or(f64::NAN),
                    )
                })
                .collect()
        };
        series.push(plot::Series::line(
            name.clone(),
            colour,
            at(&|r| r["rate"].as_f64()),
        ));
        series.push(plot::Series::dashed(
            format!("{name} 95%"),
            colour,
            at(&|r| r["wilson95"][0].as_f64()),
        ));
        series.push(plot::Series::dashed(
            String::new(),
            colour,
            at(&|r| r["wilson95"][1].as_f64()),
        ));
    }
    let passable: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| {
            p.passable
                .map(|w| (p.value, w.passable as f64 / w.of.max(1) as f64))
        })
        .collect();
    if !passable.is_empty() {
        series.push(plot::Series::dashed(
            "passable worlds",
            plot::GREY,
            passable,
        ));
    }
    let chart = plot::LineChart::new(
        format!("success against {key}, {worlds} worlds per point (95% Wilson intervals dashed)"),
        format!("{key} ({unit})"),
        "success rate",
        series,
    );
    let layout = plot::Layout {
        panel_width: 720,
        panel_height: 420,
        columns: 1,
    };
    plot::save_png(path, &[plot::Panel::Line(chart)], &layout)?;
    Ok(())
}
