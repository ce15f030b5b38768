use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context as _, bail};
use clap::Args;
use depthgen_datasets::fsio::write_atomic;
use depthgen_datasets::manifest::Shard;
use depthgen_deploy::collision::readout::GridReadout;
use depthgen_deploy::nmpc::THESIS_COLLISION_WEIGHT;
use depthgen_deploy::runtime::ReferenceYaw;
use depthgen_export::perception::BundlePerception;
use depthgen_gen::fly::recording::{RecordTarget, RecordingIdentity, write_recorded_manifest};
use depthgen_gen::fly::shards;
use depthgen_gen::fly::{
    ControllerChoice, FlightOutputs, FlightResult, FlightTiming, FlyConfig, Perception,
    PerceptionMode, fly_one, report,
};
use depthgen_gen::world::Family;
use depthgen_train::perception::RunPerception;
use indicatif::{ProgressBar, ProgressStyle};

/// Closed-loop flights through cluttered worlds with the collision-aware NMPC.
#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen fly --out flights/f1 --worlds 50 --compare oracle,none --threads 2\n  depthgen fly --out flights/f1 --worlds 50 --perception depth --spacing 2.5 --speed 3\n  depthgen fly --out flights/s1 --perception run:runs/scratch --worlds 20\n  depthgen fly --out flights/tune --sweep qc=1,1e3,1e4,1e5 --worlds 10   # on the tuning seeds\n  depthgen fly --out curves/spacing --worlds 50 --compare oracle,none --curve spacing=1.5,2,2.5,3   # curve.png\n  depthgen fly --out flights/r1 --seed 2000000 --worlds 24 --perception run:runs/scratch --record data/r1   # DAgger data\n\nOutputs: summary.md / summary.json / summary.png (rates with 95% Wilson intervals per mode), flights.json\n(one line per flight), timing.json (solve times, simulated s per wall s: differ between runs),\n<mode>/flight-NNNNN.mcap (Foxglove replay: /world scene, /tf, /camera/image with the oracle and model grids\n(/perception/grid/oracle, /perception/grid/model), /nmpc/plan/line coloured by c, /nmpc/reference/line,\n/drone/state, /nmpc/collision) and <mode>/flight-NNNNN.png (top-down, thesis fig. 4.1: reference dashed red, path coloured by c) and
<mode>/flight-NNNNN-axes.png (fig. 4.4: x, y, z against the reference and c over time)."
)]
pub struct FlyArgs {
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Number of seeded worlds.
    #[arg(long, default_value_t = 10)]
    worlds: u32,
    /// Seed of the worlds (world i depends on the seed and i only).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// World family (forest, corridor, room, warehouse).
    #[arg(long, default_value = "forest")]
    family: Family,
    /// Smallest distance between forest obstacles, m (1.5..3) [default: 3, the benchmark's].
    #[arg(long)]
    spacing: Option<f64>,
    /// Cruise speed of the reference, m/s (0.5..5).
    #[arg(long)]
    speed: Option<f64>,
    /// Perception: oracle, depth, none, or run:DIR (a scratch-baseline run folder, or a bundle
    /// from `depthgen export`, which flies any run, Depth-Anything encoder included).
    #[arg(long, default_value = "oracle")]
    perception: PerceptionMode,
    /// Several perception modes on the same worlds, in one table (replaces --perception).
    #[arg(long, value_delimiter = ',')]
    compare: Option<Vec<PerceptionMode>>,
    /// Collision weight Q_c (default: the tuned one).
    #[arg(long, conflicts_with = "thesis")]
    qc: Option<f64>,
    /// Clearance weight Q_d: the distance kept from every patch (0 = off; default: the tuned
    /// one).
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    qd: Option<f64>,
    /// The clearance term's obstacle memory, s: patches that left the view stay for the
    /// distance term only (0 = c's patches; default 0.5).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    clearance_memory: Option<f64>,
    /// The clearance memory's remembered patches merged per voxel of this side, m: fewer boxes,
    /// never more clearance than the raw patches (0 = unmerged).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    clearance_merge: Option<f64>,
    /// The thesis' controller: Q_c = 1, no view or clearance term and the reference on the line
    /// at constant speed (no lateral slack, no escape direction, no speed governor or bound; with
    /// --reference-lead 0 also the thesis' free-running reference clock).
    #[arg(long, conflicts_with_all = ["reference_slack", "escape_aim", "planner", "qd", "clearance_memory", "clearance_merge", "speed_governor"])]
    thesis: bool,
    /// Speed governor headway, s: above 2 m/s the reference slows while an obstacle in the
    /// corridor ahead is nearer than this at --speed (0 = off) [default: 0.75].
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    speed_governor: Option<f64>,
    /// Reference governor: the line reference stays at most this many seconds (of --speed) ahead
    /// of the drone along the line; 0 = off, the thesis' free-running clock [default: 0.5].
    #[arg(long)]
    reference_lead: Option<f64>,
    /// Where the reference attitude faces: world-x (the thesis', default) or velocity (toward
    /// the drone's horizontal velocity, at most 60 deg off the line: it looks where it swerves).
    #[arg(long, value_parser = parse_reference_yaw)]
    reference_yaw: Option<ReferenceYaw>,
    /// Lateral slack of the line reference, m: it stays at most this far nearer the line than a
    /// drone pushed off it (0 = off, the thesis' line; default 0.25).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    reference_slack: Option<f64>,
    /// Escape direction: where the newest frame closes the way, the reference steers toward
    /// the point this far along the nearest gap's heading, m (default 0 = off; 2 is the
    /// setting tried).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    escape_aim: Option<f64>,
    /// Gap planner: the reference follows a path planned this far ahead through a map of the
    /// frames' obstacles, m (default 0 = off; 6 is the setting tried). Replaces the escape.
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    planner: Option<f64>,
    /// Obstacle memory, s: patches of past frames kept where the newest cannot see them
    /// (default 0: the latest frame only, the thesis').
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    memory: Option<f64>,
    /// Perception latency, s (default one camera period).
    #[arg(long)]
    latency: Option<f64>,
    /// run: modes: each cell's depth as this lower quantile of the model's bin distribution,
    /// 0 < Q < 1 (default: the expectation, as trained).
    #[arg(long, value_name = "Q")]
    grid_quantile: Option<f64>,
    /// Camera (perception) rate, Hz.
    #[arg(long)]
    camera_rate: Option<f64>,
    /// Every setting as JSON (the FlyConfig of gen/src/fly/mod.rs); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Flights in parallel.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Tune: fly the tuning worlds (seed + 1000000) for each value, e.g. qc=1,1e3,1e4.
    #[arg(long)]
    sweep: Option<String>,
    /// A curve on the given worlds: every mode at each value of `spacing` (m) or `speed` (m/s),
    /// e.g. spacing=1.5,2,2.5,3; each point in OUT/<key>-<value>/ (a rerun skips finished
    /// points), then OUT/curve.{json,md,png}.
    #[arg(long, value_name = "KEY=V1,V2,...", conflicts_with = "sweep")]
    curve: Option<String>,
    /// With --curve: draw the modes of an earlier curve of the same worlds and flight config
    /// (its curve.json) beside this run's, without flying them again.
    #[arg(
        long,
        value_name = "CURVE_JSON",
        requires = "curve",
        conflicts_with = "shard"
    )]
    beside: Option<PathBuf>,
    /// No MCAP per flight (PNG and summaries only).
    #[arg(long)]
    no_mcap: bool,
    /// Also write every flight that has a camera as a sequence of a dataset in DIR (RGB, exact
    /// depth, labels, state; `DIR/manifest.json`), for training on the model's own flights
    /// (DAgger). Tuning worlds only: --seed 1000000 or above.
    #[arg(long, value_name = "DIR", conflicts_with = "sweep")]
    record: Option<PathBuf>,
    /// Fly only the worlds I, I + N, ... of every mode (one task of an array), e.g. 0/4, or
    /// `auto` from the cluster engine's array; `depthgen merge` joins the shards' folders into
    /// one run's outputs.
    #[arg(long, value_parser = super::shard::parse_shard)]
    shard: Option<super::shard::ShardArg>,
    /// --shard auto: the number of tasks where the engine does not say it (Kubernetes, AWS
    /// Batch).
    #[arg(long, requires = "shard")]
    shards: Option<u32>,
    /// No progress bar and no summary on stdout (the files are written all the same).
    #[arg(long)]
    quiet: bool,
    /// Who closes the loop: the deployment controller in this process, a `cfmpc` process per
    /// flight over the UDP protocol on loopback, or a `cfmpc --px4` process per flight with this
    /// simulator playing PX4 over DDS (grids only: not with --perception depth).
    #[arg(long, value_enum, default_value_t = ControllerArg::InProcess)]
    controller: ControllerArg,
    /// The cfmpc binary for --controller cfmpc/px4 [default: `cfmpc` beside this executable].
    #[arg(long)]
    cfmpc: Option<PathBuf>,
    /// --controller px4: the PX4 release whose topics cfmpc and the simulated PX4 speak
    /// [default: 1.16].
    #[arg(long)]
    px4_release: Option<depthgen_deploy::px4::Release>,
    /// --controller px4: what cfmpc sends (thrust-torque or motors; rates needs PX4's rate loop)
    /// [default: thrust-torque].
    #[arg(long)]
    px4_command: Option<depthgen_deploy::px4::bridge::CommandMode>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ControllerArg {
    InProcess,
    Cfmpc,
    Px4,
}

/// The controller of every flight; a cfmpc binary must exist before the first flight.
fn controller_choice(args: &FlyArgs, modes: &[PerceptionMode]) -> anyhow::Result<ControllerChoice> {
    if args.controller == ControllerArg::InProcess {
        return Ok(ControllerChoice::InProcess);
    }
    let name = if args.controller == ControllerArg::Px4 {
        "px4"
    } else {
        "cfmpc"
    };
    if modes.contains(&PerceptionMode::Depth) {
        bail!(
            "--controller {name} takes grids over the protocol: --perception depth runs in process only"
        );
    }
    let px4_command = args
        .px4_command
        .unwrap_or(depthgen_deploy::px4::bridge::CommandMode::ThrustTorque);
    if args.controller == ControllerArg::Px4
        && px4_command == depthgen_deploy::px4::bridge::CommandMode::Rates
    {
        bail!(
            "--px4-command rates: the simulator has no PX4 rate controller; use thrust-torque or motors"
        );
    }
    let binary = match &args.cfmpc {
        Some(b) => b.clone(),
        None => std::env::current_exe()
            .context("locating this executable")?
            .with_file_name("cfmpc"),
    };
    if !binary.is_file() {
        bail!(
            "--controller {name}: {} not found (build it with `cargo build -p depthgen-deploy --bin cfmpc`, or give --cfmpc PATH)",
            binary.display()
        );
    }
    if args.controller == ControllerArg::Px4 {
        return Ok(ControllerChoice::Px4 {
            binary,
            release: args
                .px4_release
                .unwrap_or(depthgen_deploy::px4::Release::V1_16),
            command: px4_command,
        });
    }
    Ok(ControllerChoice::Cfmpc { binary })
}

/// A trained model as the closed loop's perception: a run folder (burn, scratch-baseline runs),
/// or a bundle from `depthgen export` (tract; any run, the Depth-Anything encoder included).
enum RunAdapter {
    Run(Box<RunPerception>),
    Bundle(Box<BundlePerception>),
}

impl RunAdapter {
    /// A run folder holds `config.json`, a bundle `manifest.json` and its graphs; `readout` says
    /// how the grid is read off the bin distribution, `camera_hz` how often frames come.
    fn load(dir: &Path, readout: GridReadout, camera_hz: f64) -> anyhow::Result<Self> {
        if dir.join("config.json").exists() {
            let run = RunPerception::load(dir, camera_hz)?.with_readout(readout);
            Ok(Self::Run(Box::new(run)))
        } else if dir.join("manifest.json").exists() {
            let bundle = BundlePerception::load(dir)?.with_readout(readout);
            bundle.check_camera_rate(camera_hz)?;
            Ok(Self::Bundle(Box::new(bundle)))
        } else {
            bail!(
                "{}: neither a run folder (config.json) nor a bundle (manifest.json)",
                dir.display()
            )
        }
    }
}

impl Perception for RunAdapter {
    fn grid(&mut self, rgb: &[u8], width: u32, height: u32) -> Result<[f32; 28], String> {
        let g = match self {
            Self::Run(p) => p.grid(rgb, width, height).map_err(|e| e.to_string())?,
            Self::Bundle(p) => p
                .grid(rgb, width as usize, height as usize)
                .map_err(|e| e.to_string())?,
        };
        g.try_into()
            .map_err(|g: Vec<f32>| format!("the model predicts {} cells, expected 4 x 7", g.len()))
    }
}

fn fly_config(args: &FlyArgs) -> anyhow::Result<FlyConfig> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading --config {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("--config {}: not a fly config", path.display()))?
        }
        None => FlyConfig::default(),
    };
    cfg.family = args.family;
    if let Some(s) = args.spacing {
        cfg.forest.spacing_m = s;
    }
    if let Some(v) = args.speed {
        cfg.speed_mps = v;
    }
    if let Some(r) = args.camera_rate {
        cfg.camera.rate_hz = r;
        cfg.latency_s = 1.0 / r;
    }
    if let Some(l) = args.latency {
        cfg.latency_s = l;
    }
    if let Some(q) = args.qc {
        cfg.nmpc.collision.weight = q;
    }
    if args.thesis {
        cfg.nmpc.collision.weight = THESIS_COLLISION_WEIGHT;
        cfg.nmpc.view.weight = 0.0;
        cfg.nmpc.clearance.weight = 0.0;
        cfg.clearance_memory_s = 0.0;
        cfg.reference_lateral_slack_m = 0.0;
        cfg.escape.aim_m = 0.0;
        cfg.planner.horizon_m = 0.0;
        cfg.speed_governor.headway_s = 0.0;
        cfg.speed_bound_ratio = 0.0;
    }
    if let Some(h) = args.speed_governor {
        cfg.speed_governor.headway_s = h;
    }
    if let Some(qd) = args.qd {
        cfg.nmpc.clearance.weight = qd;
    }
    if let Some(memory) = args.clearance_memory {
        cfg.clearance_memory_s = memory;
    }
    if let Some(voxel) = args.clearance_merge {
        cfg.clearance_merge_m = voxel;
    }
    if let Some(l) = args.reference_lead {
        cfg.reference_lead_s = l;
    }
    if let Some(yaw) = args.reference_yaw {
        cfg.reference_yaw = yaw;
    }
    if let Some(slack) = args.reference_slack {
        cfg.reference_lateral_slack_m = slack;
    }
    if let Some(aim) = args.escape_aim {
        cfg.escape.aim_m = aim;
    }
    if let Some(horizon) = args.planner {
        cfg.planner.horizon_m = horizon;
    }
    if let Some(memory) = args.memory {
        cfg.memory_s = memory;
    }
    if args.grid_quantile.is_some() {
        cfg.grid_quantile = args.grid_quantile;
    }
    cfg.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    if !(1..=100_000).contains(&args.worlds) {
        bail!("--worlds {}: expected 1..=100000", args.worlds);
    }
    if !(1..=64).contains(&args.threads) {
        bail!("--threads {}: expected 1..=64", args.threads);
    }
    Ok(cfg)
}

/// The (mode, world) pairs this run flies, in (mode, world) order: every world, or the
/// shard's.
fn flight_jobs(worlds: u32, modes: usize, shard: Option<Shard>) -> Vec<(usize, u32)> {
    (0..modes)
        .flat_map(|m| (0..worlds).map(move |w| (m, w)))
        .filter(|&(_, w)| depthgen_gen::fly::shards::flies(shard, w))
        .collect()
}

/// Flies the (mode, world) pairs `jobs` on `threads` threads; results in the order of `jobs`.
fn fly_all(
    cfg: &FlyConfig,
    args: &FlyArgs,
    (seed, jobs): (u64, &[(usize, u32)]),
    modes: &[PerceptionMode],
    out: Option<&Path>,
    bar: &ProgressBar,
) -> anyhow::Result<Vec<(FlightResult, FlightTiming)>> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<(FlightResult, FlightTiming)>>> =
        Mutex::new(vec![None; jobs.len()]);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let job = FlightJob {
        cfg,
        seed,
        out,
        no_mcap: args.no_mcap,
        controller: controller_choice(args, modes)?,
        metadata: report::flight_metadata(cfg, seed)?,
        record: recording(cfg, args, modes)?,
    };
    std::thread::scope(|scope| {
        for _ in 0..args.threads.min(jobs.len()) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= jobs.len() || first_error.lock().map(|e| e.is_some()).unwrap_or(true) {
                        return;
                    }
                    let (m, w) = jobs[i];
                    match job.fly(&modes[m], w) {
                        Ok(r) => {
                            if let Ok(mut all) = results.lock() {
                                all[i] = Some(r);
                            }
                            bar.inc(1);
                        }
                        Err(e) => {
                            if let Ok(mut slot) = first_error.lock() {
                                slot.get_or_insert(e);
                            }
                            return;
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let all = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a flight thread panicked"))?;
    if let Some(rec) = &job.record {
        let shard = super::shard::resolve_shard(args.shard, args.shards)?;
        write_recorded_manifest(
            &rec.dir,
            &rec.identity,
            &rec.files(modes, args.worlds),
            shard,
        )
        .with_context(|| format!("--record {}", rec.dir.display()))?;
    }
    all.into_iter()
        .map(|r| r.context("a flight did not finish"))
        .collect()
}

/// `--record DIR`: where flights become dataset sequences, and what the set is made with; the
/// folder's lock is held for the whole run.
struct Recording {
    dir: PathBuf,
    identity: RecordingIdentity,
    hash: String,
    _lock: depthgen_datasets::fsio::FolderLock,
}

impl Recording {
    /// The sequence index and file of flight (`mode`, world `w`); None without a camera.
    fn target(&self, mode: &PerceptionMode, w: u32) -> Option<(u32, PathBuf)> {
        let index = self.identity.index(mode, w)?;
        Some((
            index,
            self.dir.join(depthgen_datasets::sequence_file_name(index)),
        ))
    }

    /// The sequence files the flights wrote, in index order.
    fn files(&self, modes: &[PerceptionMode], worlds: u32) -> Vec<PathBuf> {
        modes
            .iter()
            .flat_map(|m| (0..worlds).filter_map(move |w| self.target(m, w)))
            .map(|(_, path)| path)
            .filter(|p| p.is_file())
            .collect()
    }
}

/// The `--record` folder, checked: created and locked (no other depthgen job writes there), and
/// holding nothing but this recording's own files: its manifest, or (an interrupted run) its
/// own sequences. A folder of anything else is refused, never written into.
fn recording(
    cfg: &FlyConfig,
    args: &FlyArgs,
    modes: &[PerceptionMode],
) -> anyhow::Result<Option<Recording>> {
    let Some(dir) = &args.record else {
        return Ok(None);
    };
    let identity = RecordingIdentity::new(cfg, args.seed, args.worlds, modes)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let hash = identity.hash();
    let shard = super::shard::resolve_shard(args.shard, args.shards)?;
    let manifest = dir.join(depthgen_gen::fly::recording::recorded_manifest_name(shard));
    if manifest.exists() {
        let old = depthgen_datasets::Manifest::read(&manifest)
            .with_context(|| format!("--record {}: reading its manifest", dir.display()))?;
        if old.config_hash != hash {
            bail!(
                "--record {}: holds a dataset made with other settings ({}); choose a new folder",
                dir.display(),
                depthgen_datasets::manifest::json_differences(&old.config, &identity.config(), 4)
                    .join(", ")
            );
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating --record {}", dir.display()))?;
    let lock = depthgen_datasets::fsio::FolderLock::acquire(dir)
        .with_context(|| format!("--record {}", dir.display()))?;
    if !manifest.exists() {
        only_own_sequences(dir, &hash, identity.total_sequences())?;
    }
    Ok(Some(Recording {
        dir: dir.clone(),
        identity,
        hash,
        _lock: lock,
    }))
}

/// Every file in a `--record` folder without a manifest is the lock, a temporary (replaced) or
/// a sequence this recording wrote (its settings' hash); anything else is refused by name.
fn only_own_sequences(dir: &Path, hash: &str, total: u32) -> anyhow::Result<()> {
    let entries = std::fs::read_dir(dir)
        .with_context(|| format!("--record {}: reading it", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("--record {}: reading it", dir.display()))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == depthgen_datasets::fsio::LOCK_FILE || name.ends_with(".tmp") {
            continue;
        }
        let own = name.starts_with("seq-")
            && name.ends_with(".mcap")
            && entry.file_type().is_ok_and(|t| t.is_file())
            && depthgen_datasets::SequenceEntry::from_file(&entry.path(), total)
                .is_ok_and(|e| e.record.config_hash == hash);
        if !own {
            bail!(
                "--record {}: holds {name}, which is not this recording's (no depthgen manifest here): choose an empty or new folder",
                dir.display()
            );
        }
    }
    Ok(())
}

/// What every flight of a run shares: settings, output folder, controller, MCAP metadata.
struct FlightJob<'a> {
    cfg: &'a FlyConfig,
    seed: u64,
    out: Option<&'a Path>,
    no_mcap: bool,
    controller: ControllerChoice,
    metadata: BTreeMap<String, String>,
    record: Option<Recording>,
}

impl FlightJob<'_> {
    /// Flies world `w` with `mode`: its model loaded, its output files under `<out>/<mode>/`.
    fn fly(&self, mode: &PerceptionMode, w: u32) -> anyhow::Result<(FlightResult, FlightTiming)> {
        let mut adapter = match mode {
            PerceptionMode::Run(dir) => Some(
                RunAdapter::load(
                    Path::new(dir),
                    self.cfg.grid_readout(),
                    self.cfg.camera.rate_hz,
                )
                .with_context(|| format!("--perception run:{dir}"))?,
            ),
            _ => None,
        };
        let dir = self.out.map(|o| o.join(mode_dir(mode)));
        if let Some(d) = &dir {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        let mcap = dir
            .as_ref()
            .filter(|_| !self.no_mcap)
            .map(|d| d.join(format!("flight-{w:05}.mcap")));
        let png = dir.as_ref().map(|d| d.join(format!("flight-{w:05}.png")));
        let perception = adapter.as_mut().map(|a| a as &mut dyn Perception);
        let record_target = self
            .record
            .as_ref()
            .and_then(|r| Some((r, r.target(mode, w)?)));
        let record = record_target
            .as_ref()
            .map(|(r, (index, path))| RecordTarget {
                path,
                index: *index,
                identity: &r.identity,
                hash: &r.hash,
            });
        let outputs = FlightOutputs {
            mcap: mcap.as_deref(),
            png: png.as_deref(),
            record,
        };
        fly_one(
            self.cfg,
            self.seed,
            w,
            mode,
            perception,
            outputs,
            &self.metadata,
            &self.controller,
        )
        .map_err(|e| anyhow::anyhow!("flight {w} ({}): {e}", mode.name()))
    }
}

/// A file-system-safe folder name for a mode.
fn mode_dir(mode: &PerceptionMode) -> String {
    match mode {
        PerceptionMode::Run(dir) => format!(
            "run-{}",
            Path::new(dir)
                .file_name()
                .and_then(|s| s.to_str())
                .unwrap_or("model")
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                })
                .collect::<String>()
        ),
        m => m.name(),
    }
}

fn progress(total: u64, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} flights {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// A setting that only a `run:` mode reads, given without one: refused rather than ignored.
fn no_effect_without_a_model(args: &FlyArgs, what: &str) -> anyhow::Result<()> {
    if flown_modes(args)
        .iter()
        .any(|m| matches!(m, PerceptionMode::Run(_)))
    {
        return Ok(());
    }
    bail!(
        "{what} reads a model's bin distribution: it has no effect without a run: mode (--perception run:DIR or --compare ...,run:DIR)"
    )
}

/// Flags of the PX4 controller given with another controller: refused rather than ignored.
fn px4_flags_need_px4(args: &FlyArgs) -> anyhow::Result<()> {
    if args.controller != ControllerArg::Px4 {
        for (flag, given) in [
            ("--px4-release", args.px4_release.is_some()),
            ("--px4-command", args.px4_command.is_some()),
        ] {
            if given {
                bail!("{flag} has no effect without --controller px4");
            }
        }
    }
    Ok(())
}

/// The settings checked as `run` checks them before its first flight, nothing flown.
pub fn check(args: &FlyArgs) -> anyhow::Result<FlyConfig> {
    let cfg = fly_config(args)?;
    if args.grid_quantile.is_some() {
        no_effect_without_a_model(args, "--grid-quantile")?;
    }
    px4_flags_need_px4(args)?;
    Ok(cfg)
}

pub fn run(args: &FlyArgs) -> anyhow::Result<()> {
    let cfg = check(args)?;
    if let Some(sweep) = &args.sweep {
        return run_sweep(&cfg, args, sweep);
    }
    if let Some(curve) = &args.curve {
        return run_curve(&cfg, args, curve);
    }
    let modes = flown_modes(args);
    let report = fly_into(&args.out, &cfg, args, &modes, "")?;
    if !args.quiet {
        use std::io::Write as _;
        let mut stdout = std::io::stdout().lock();
        let _ = writeln!(stdout, "{}", report.summary_md);
        let _ = writeln!(stdout, "{}", serde_json::to_string(&report.timing)?);
    }
    Ok(())
}

/// The modes a command flies: `--compare`, or `--perception` alone.
fn flown_modes(args: &FlyArgs) -> Vec<PerceptionMode> {
    args.compare
        .clone()
        .unwrap_or_else(|| vec![args.perception.clone()])
}

/// Every mode of `modes` on `--seed`'s worlds with `cfg`, into `dir` with its report
/// (`label` on the progress bar).
fn fly_into(
    dir: &Path,
    cfg: &FlyConfig,
    args: &FlyArgs,
    modes: &[PerceptionMode],
    label: &str,
) -> anyhow::Result<report::Report> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let shard = super::shard::resolve_shard(args.shard, args.shards)?;
    let jobs = flight_jobs(args.worlds, modes.len(), shard);
    let bar = progress(jobs.len() as u64, args.quiet);
    bar.set_message(label.to_string());
    let flights = fly_all(cfg, args, (args.seed, &jobs), modes, Some(dir), &bar)?;
    bar.finish_and_clear();
    let report = report::write_report(dir, cfg, (args.seed, args.worlds), modes, &flights)?;
    if let Some(shard) = shard {
        let record = shard_record(shard, cfg, args, modes, &jobs, flights);
        depthgen_gen::fly::shards::write_shard(dir, &record)?;
    }
    Ok(report)
}

/// What `--shard` leaves beside its outputs for `merge`: the run and its flights.
fn shard_record(
    shard: Shard,
    cfg: &FlyConfig,
    args: &FlyArgs,
    modes: &[PerceptionMode],
    jobs: &[(usize, u32)],
    flights: Vec<(FlightResult, FlightTiming)>,
) -> depthgen_gen::fly::shards::FlightShard {
    use depthgen_gen::fly::shards::{FlightShard, ShardFlight};
    FlightShard {
        shard,
        seed: args.seed,
        worlds: args.worlds,
        modes: modes.iter().map(PerceptionMode::name).collect(),
        config: cfg.clone(),
        flights: jobs
            .iter()
            .zip(flights)
            .map(|(&(mode, world), (result, timing))| ShardFlight {
                mode,
                world,
                result,
                timing,
            })
            .collect(),
    }
}

/// A shard of a curve: every point flown on the shard's worlds (each point folder holds its flight
/// shard; a point whose shard record is there is kept), then the curve's shard record; `merge`
/// of the shards writes the points and the curve files one run writes.
fn curve_shard(
    args: &FlyArgs,
    (key, unit): (&str, &str),
    configs: &[(f64, FlyConfig)],
    modes: &[PerceptionMode],
    shard: depthgen_datasets::manifest::Shard,
) -> anyhow::Result<()> {
    use depthgen_gen::fly::shards::{CurveShard, shard_file_name, write_curve_shard};
    for (value, c) in configs {
        let dir = args.out.join(CurveShard::point_dir(key, *value));
        if !dir.join(shard_file_name(shard)).exists() {
            fly_into(&dir, c, args, modes, &format!("{key} {value}"))?;
        }
    }
    let record = CurveShard {
        shard,
        key: key.to_string(),
        unit: unit.to_string(),
        values: configs.iter().map(|(v, _)| *v).collect(),
        seed: args.seed,
        worlds: args.worlds,
    };
    write_curve_shard(&args.out, &record)?;
    if !args.quiet {
        outln!(
            "curve shard {}/{} written: merge every shard's --out to get the curve",
            shard.index,
            shard.count
        );
    }
    Ok(())
}

/// `--curve spacing=a,b,c` / `speed=a,b,c`: every mode at each value on `--seed`'s worlds,
/// each point a complete fly output (resumable by point), then the curve files, with the modes
/// of `--beside`'s earlier curve drawn beside this run's.
fn run_curve(cfg: &FlyConfig, args: &FlyArgs, curve: &str) -> anyhow::Result<()> {
    let (key, values) = curve
        .split_once('=')
        .context("--curve: expected KEY=V1,V2,... e.g. spacing=1.5,2,2.5,3")?;
    let unit = match key {
        "spacing" => "m",
        "speed" => "m/s",
        _ => bail!("--curve: unknown key '{key}' (expected spacing or speed)"),
    };
    let configs = curve_configs(cfg, key, values)?;
    let beside = args
        .beside
        .as_ref()
        .map(|path| check_beside(path, (key, args), &configs))
        .transpose()?;
    let modes = flown_modes(args);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    if let Some(shard) = super::shard::resolve_shard(args.shard, args.shards)? {
        return curve_shard(args, (key, unit), &configs, &modes, shard);
    }
    let mut points = Vec::new();
    for (value, c) in &configs {
        let dir = args.out.join(format!("{key}-{value}"));
        points.push(curve_point(&dir, *value, c, args, &modes, key)?);
    }
    if let (Some(path), Some(beside)) = (&args.beside, &beside) {
        report::add_beside_modes(&mut points, beside, path, (key, args.seed, args.worlds))
            .context("--beside")?;
    }
    let md = report::write_curve(&args.out, (key, unit), (args.seed, args.worlds), &points)?;
    if !args.quiet {
        outln!("{md}");
    }
    Ok(())
}

/// `--beside`'s curve.json, read and checked against this curve's worlds and configs before any
/// point is flown.
fn check_beside(
    path: &Path,
    (key, args): (&str, &FlyArgs),
    configs: &[(f64, FlyConfig)],
) -> anyhow::Result<serde_json::Value> {
    let beside = report::read_curve(path).context("--beside")?;
    let configs = configs
        .iter()
        .map(|(v, c)| Ok((*v, serde_json::to_value(c)?)))
        .collect::<Result<Vec<_>, serde_json::Error>>()?;
    report::check_beside(&beside, path, (key, args.seed, args.worlds), &configs)
        .context("--beside")?;
    Ok(beside)
}

/// The flight config of each value of `--curve KEY=V1,V2,...`, each value checked.
fn curve_configs(
    cfg: &FlyConfig,
    key: &str,
    values: &str,
) -> anyhow::Result<Vec<(f64, FlyConfig)>> {
    let mut configs: Vec<(f64, FlyConfig)> = Vec::new();
    for v in values.split(',') {
        let value: f64 = v
            .trim()
            .parse()
            .map_err(|_| anyhow::anyhow!("--curve {key}: '{v}' is not a number"))?;
        if configs.iter().any(|(seen, _)| *seen == value) {
            bail!("--curve {key}: {value} is listed twice");
        }
        let mut c = cfg.clone();
        if key == "spacing" {
            c.forest.spacing_m = value;
        } else {
            c.speed_mps = value;
        }
        c.validate()
            .map_err(|e| anyhow::anyhow!("--curve {key}={value}: {e}"))?;
        configs.push((value, c));
    }
    Ok(configs)
}

/// One point of a curve: flown into `dir` unless its `summary.json` is there, which must then be
/// of this run's modes and world count.
fn curve_point(
    dir: &Path,
    value: f64,
    c: &FlyConfig,
    args: &FlyArgs,
    modes: &[PerceptionMode],
    key: &str,
) -> anyhow::Result<report::CurvePoint> {
    let summary = dir.join("summary.json");
    if !summary.exists() {
        fly_into(dir, c, args, modes, &format!("{key} {value}"))?;
    }
    let s: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&summary).with_context(|| format!("reading {}", summary.display()))?,
    )
    .with_context(|| format!("{}: not a fly summary", summary.display()))?;
    let found = s["modes"].as_array().cloned().unwrap_or_default();
    let same = found.len() == modes.len()
        && found.iter().zip(modes).all(|(f, m)| {
            f["perception"].as_str() == Some(m.name().as_str())
                && f["flights"].as_u64() == Some(u64::from(args.worlds))
        });
    if !same {
        bail!(
            "{}: another run's point (other modes or world count): remove the folder or repeat that command",
            summary.display()
        );
    }
    Ok(report::CurvePoint::from_summary(value, &s))
}

/// `--sweep qc=a,b,c`: each value on the tuning worlds (seed + 1000000, never the evaluation
/// worlds), with the first mode of --compare / --perception; prints one JSON line per value and
/// the best (most successes, then fewest collisions, then the smaller weight).
fn run_sweep(cfg: &FlyConfig, args: &FlyArgs, sweep: &str) -> anyhow::Result<()> {
    let (key, values, configs) = sweep_configs(cfg, args, sweep)?;
    let mode = args
        .compare
        .as_ref()
        .and_then(|c| c.first().cloned())
        .unwrap_or_else(|| args.perception.clone());
    // Never wrapped: seed + 1000000 past u64::MAX would land on the evaluation worlds.
    let tuning_seed = args.seed.checked_add(1_000_000).with_context(|| {
        format!(
            "--seed {}: expected at most {} with --sweep (its tuning worlds are seed + 1000000)",
            args.seed,
            u64::MAX - 1_000_000
        )
    })?;
    let shard = super::shard::resolve_shard(args.shard, args.shards)?;
    let jobs = flight_jobs(args.worlds, 1, shard);
    let mut tally = shards::SweepTally::default();
    let mut by_value = Vec::with_capacity(values.len());
    for (&v, c) in values.iter().zip(&configs) {
        let bar = progress(jobs.len() as u64, args.quiet);
        let modes = std::slice::from_ref(&mode);
        let flights = fly_all(c, args, (tuning_seed, &jobs), modes, None, &bar)?;
        bar.finish_and_clear();
        let results: Vec<FlightResult> = flights.into_iter().map(|(r, _)| r).collect();
        if shard.is_none() {
            let refs: Vec<&FlightResult> = results.iter().collect();
            let line = tally.add((key, v), tuning_seed, &mode.name(), &refs)?;
            outln!("{line}");
        }
        by_value.push(jobs.iter().map(|&(_, w)| w).zip(results).collect());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating --out {}", args.out.display()))?;
    if let Some(shard) = shard {
        let record = shards::SweepShard {
            shard,
            key: key.to_string(),
            values,
            tuning_seed,
            worlds: args.worlds,
            mode: mode.name(),
            config: configs[0].clone(),
            flights: by_value,
        };
        shards::write_sweep_shard(&args.out, &record)?;
        return Ok(());
    }
    write_atomic(&args.out.join("sweep.jsonl"), tally.lines.as_bytes())?;
    let best = tally.best_line(key, args.worlds);
    if !best.is_empty() {
        outln!("{best}");
    }
    Ok(())
}

/// `--sweep KEY=V1,V2,...`: the key, its values and each value's config, every one checked
/// before the first flight.
fn sweep_configs<'s>(
    cfg: &FlyConfig,
    args: &FlyArgs,
    sweep: &'s str,
) -> anyhow::Result<(&'s str, Vec<f64>, Vec<FlyConfig>)> {
    let (key, values) = sweep
        .split_once('=')
        .context("--sweep: expected KEY=V1,V2,... e.g. qc=1,1e3,1e4")?;
    let values: Vec<f64> = values
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| anyhow::anyhow!("--sweep {key}: '{v}' is not a number"))
        })
        .collect::<anyhow::Result<_>>()?;
    let configs = values
        .iter()
        .map(|&v| {
            let c = cfg.with_tuned(key, v).with_context(|| {
                format!(
                    "--sweep: unknown key '{key}' (expected qc, corridor, depth, width, height, qd, clearance, thickness, brake, qvel, vmax, speed_bound, clearance_memory, merge, lead, slack, quantile, ttc0, qv, view_angle, headway, min_speed, governor_corridor, governor_rise, escape_aim, escape_open, escape_gap, escape_angle, planner, planner_clearance, planner_soft, planner_proximity, planner_lateral, planner_unknown, planner_switch, planner_corridor, planner_depth, planner_hard, planner_arcs, planner_accel, planner_slow or planner_turn)"
                )
            })?;
            c.validate()
                .map_err(|e| anyhow::anyhow!("--sweep {key}={v}: {e}"))?;
            Ok(c)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    if key == "quantile" {
        no_effect_without_a_model(args, "--sweep quantile=")?;
    }
    Ok((key, values, configs))
}

/// `--reference-yaw world-x|mission|velocity`.
fn parse_reference_yaw(s: &str) -> Result<ReferenceYaw, String> {
    serde_json::from_value(serde_json::Value::String(s.to_owned()))
        .map_err(|_| format!("'{s}': expected world-x, mission or velocity"))
}
