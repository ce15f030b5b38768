use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use depthgen_datasets::image::encode_png_rgb;
use depthgen_datasets::manifest::{SEQUENCE_METADATA, SequenceRecord, Shard};
use depthgen_datasets::writer::{BackgroundCommits, CameraFrame};
use depthgen_datasets::{
    Manifest, SequenceEntry, SequenceReader, SequenceWriter, sequence_file_name,
};
use depthgen_deploy::PinholeCamera;

use crate::GenError;
use crate::config::GenConfig;
use crate::drone;
use crate::sequence::{Packet, SequencePlan, SimTimers, simulate};

/// MuJoCo version the generator is built against.
pub const MUJOCO_VERSION: &str = "3.17.0";

/// Options of a run that never change the output.
#[derive(Clone)]
pub struct RunOptions {
    /// Sequences generated in parallel (each with a simulator/render thread and a writer thread).
    pub threads: usize,
    pub shard: Option<Shard>,
    /// Replace what a run would otherwise refuse to touch: sequences made with other settings,
    /// and sequences beyond `sequences` when the dataset shrinks (removed).
    pub force: bool,
    /// Called with the number of newly finished camera frames.
    pub progress: Arc<dyn Fn(u64) + Send + Sync>,
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("threads", &self.threads)
            .field("shard", &self.shard)
            .field("force", &self.force)
            .finish_non_exhaustive()
    }
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            shard: None,
            force: false,
            progress: Arc::new(|_| {}),
        }
    }
}

/// Seconds spent per stage over a run, summed over threads.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    pub physics_s: f64,
    pub render_s: f64,
    pub encode_s: f64,
    pub write_s: f64,
    pub frames: u64,
    pub bytes: u64,
}

impl StageTimes {
    fn add(&mut self, o: &StageTimes) {
        self.physics_s += o.physics_s;
        self.render_s += o.render_s;
        self.encode_s += o.encode_s;
        self.write_s += o.write_s;
        self.frames += o.frames;
        self.bytes += o.bytes;
    }
}

/// The result of a run: the manifest written and where the time went.
#[derive(Debug, Clone)]
pub struct GenReport {
    pub manifest: Manifest,
    pub manifest_path: PathBuf,
    /// Sequences kept from an earlier run.
    pub reused: usize,
    pub generated: usize,
    pub times: StageTimes,
    pub wall_s: f64,
}

/// The camera the config describes.
pub fn camera_of(cfg: &GenConfig) -> PinholeCamera {
    PinholeCamera::from_fovy(cfg.camera.width, cfg.camera.height, cfg.camera.fovy_deg)
}

/// The versions recorded in every dataset artefact.
pub(crate) fn versions() -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            "depthgen".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("mujoco".to_string(), MUJOCO_VERSION.to_string()),
        (
            "format".to_string(),
            depthgen_datasets::FORMAT_VERSION.to_string(),
        ),
    ])
}

/// A manifest skeleton for `cfg` (no sequences yet).
pub fn empty_manifest(cfg: &GenConfig, shard: Option<Shard>) -> Manifest {
    Manifest {
        format_version: depthgen_datasets::FORMAT_VERSION,
        versions: versions(),
        seed: cfg.seed,
        config: serde_json::to_value(cfg).expect("the config serialises"),
        config_hash: cfg.hash(),
        camera: camera_of(cfg),
        collision_model: cfg.labels,
        bins_m: depthgen_deploy::collision::depth_bins(
            8,
            cfg.labels.min_depth_m,
            cfg.labels.max_depth_m,
        ),
        shard,
        total_sequences: cfg.sequences,
        sequences: Vec::new(),
        splits: Default::default(),
        stats: Default::default(),
        augmentation: None,
    }
}

/// Keeps an existing sequence file when it is complete, verified and made with this config.
fn reusable(path: &Path, cfg: &GenConfig, index: u32) -> Option<SequenceEntry> {
    if !path.exists() {
        return None;
    }
    let entry = SequenceReader::verify(path)
        .and_then(|_| SequenceEntry::from_file(path, cfg.sequences))
        .ok()?;
    (entry.record.config_hash == cfg.hash() && entry.record.index == index).then_some(entry)
}

/// Generates the dataset (or one shard of it) into `out`, resuming from complete sequences.
pub fn generate(cfg: &GenConfig, out: &Path, run: &RunOptions) -> Result<GenReport, GenError> {
    cfg.validate()?;
    if let Some(s) = run.shard
        && (s.count == 0 || s.index >= s.count)
    {
        return Err(GenError::Plan(format!(
            "--shard {}/{}: expected I/N with I < N",
            s.index, s.count
        )));
    }
    let started = Instant::now();
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    let _lock = depthgen_datasets::fsio::FolderLock::acquire(out)?;
    remove_temp_files(out)?;
    let indices: Vec<u32> = (0..cfg.sequences)
        .filter(|&i| run.shard.is_none_or(|s| s.contains(i)))
        .collect();
    check_existing(cfg, out, run)?;

    let mut entries = Vec::new();
    let mut pending = Vec::new();
    for &i in &indices {
        let path = out.join(sequence_file_name(i));
        match reusable(&path, cfg, i) {
            Some(entry) => {
                (run.progress)(u64::from(entry.record.frames));
                entries.push(entry);
            }
            None => pending.push(i),
        }
    }
    let reused = entries.len();

    let times = generate_pending(cfg, out, run, &pending, &mut entries)?;

    let mut manifest = empty_manifest(cfg, run.shard);
    manifest.sequences = entries;
    manifest.finalize();
    let manifest_path = out.join(
        run.shard
            .map_or_else(|| "manifest.json".to_string(), |s| s.manifest_name()),
    );
    manifest.write(&manifest_path)?;
    Ok(GenReport {
        manifest,
        manifest_path,
        reused,
        generated: pending.len(),
        times,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Generates the `pending` sequences on `run.threads` threads (the first failure stops the
/// others), appends their entries and returns where the time went.
fn generate_pending(
    cfg: &GenConfig,
    out: &Path,
    run: &RunOptions,
    pending: &[u32],
    entries: &mut Vec<SequenceEntry>,
) -> Result<StageTimes, GenError> {
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<Result<(SequenceEntry, StageTimes), GenError>>> = Mutex::new(Vec::new());
    let threads = run.threads.clamp(1, pending.len().max(1));
    let commits = BackgroundCommits::start();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&index) = pending.get(k) else { break };
                    let result = generate_sequence(cfg, out, index, run, &commits);
                    if result.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    results
                        .lock()
                        .expect("no panics while holding the lock")
                        .push(result);
                }
            });
        }
    });
    // Every sequence is synced and in place before the manifest names it.
    commits.finish()?;
    let mut times = StageTimes::default();
    for result in results.into_inner().expect("threads joined") {
        let (entry, t) = result?;
        times.add(&t);
        entries.push(entry);
    }
    Ok(times)
}

/// Index of a `seq-NNNNN.mcap` file name.
fn sequence_index(name: &str) -> Option<u32> {
    name.strip_prefix("seq-")?
        .strip_suffix(".mcap")?
        .parse()
        .ok()
}

/// Refuses to replace data without a word: sequences beyond `cfg.sequences` (a shrinking
/// dataset) and sequences of this run made with other settings are errors that name them and
/// the settings that differ, unless `run.force` (then the extra files are removed and the
/// others regenerated).
fn check_existing(cfg: &GenConfig, out: &Path, run: &RunOptions) -> Result<(), GenError> {
    let mut extra = Vec::new();
    let mut changed = Vec::new();
    let identity = cfg.sequence_identity();
    let hash = cfg.hash();
    let mut names: Vec<(u32, PathBuf)> = std::fs::read_dir(out)
        .map_err(|e| GenError::io(out, e))?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name();
            sequence_index(name.to_str()?).map(|i| (i, e.path()))
        })
        .collect();
    names.sort();
    for (index, path) in names {
        if index >= cfg.sequences {
            extra.push(path);
            continue;
        }
        if run.shard.is_some_and(|s| !s.contains(index)) {
            continue;
        }
        if let Some(what) = made_with_other_settings(&path, &hash, &identity) {
            changed.push(format!("{} ({what})", path.display()));
        }
    }
    if run.force {
        for path in &extra {
            std::fs::remove_file(path).map_err(|e| GenError::io(path, e))?;
        }
        return Ok(());
    }
    if !extra.is_empty() {
        return Err(GenError::Plan(format!(
            "{} holds {} sequence(s) beyond --sequences {} (first: {}); pass --force to remove them, or raise --sequences",
            out.display(),
            extra.len(),
            cfg.sequences,
            extra[0].display()
        )));
    }
    if !changed.is_empty() {
        return Err(GenError::Plan(format!(
            "{} sequence(s) were made with other settings and would be replaced: {}; pass --force to regenerate them, or choose another --out",
            changed.len(),
            changed
                .iter()
                .take(3)
                .cloned()
                .collect::<Vec<_>>()
                .join("; ")
        )));
    }
    Ok(())
}

/// How a complete sequence file made with other settings than `hash` differs from `identity`
/// (None for a file made with these settings, or unreadable or incomplete: what resume
/// regenerates). Only the metadata is read: `reusable` hashes the files resume keeps.
fn made_with_other_settings(
    path: &Path,
    hash: &str,
    identity: &serde_json::Value,
) -> Option<String> {
    let metadata = SequenceReader::open(path)
        .ok()
        .and_then(|r| r.metadata(SEQUENCE_METADATA).ok().flatten())?;
    let record = metadata
        .get("record")
        .and_then(|r| serde_json::from_str::<SequenceRecord>(r).ok())?;
    if record.config_hash == hash {
        return None;
    }
    let old = metadata
        .get("config")
        .and_then(|c| serde_json::from_str::<serde_json::Value>(c).ok())
        .map(|mut v| {
            if let Some(map) = v.as_object_mut() {
                map.remove("sequences");
            }
            v
        });
    let differences = old
        .map(|old| depthgen_datasets::manifest::json_differences(&old, identity, 6))
        .unwrap_or_default();
    Some(if differences.is_empty() {
        "made by another depthgen version".to_string()
    } else {
        differences.join(", ")
    })
}

fn remove_temp_files(out: &Path) -> Result<(), GenError> {
    let entries = std::fs::read_dir(out).map_err(|e| GenError::io(out, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("seq-") && name.ends_with(".tmp") {
            std::fs::remove_file(entry.path()).map_err(|e| GenError::io(entry.path(), e))?;
        }
    }
    Ok(())
}

/// Simulates, renders and writes sequence `index`; the writer runs on its own thread so PNG
/// encoding and chunk compression overlap rendering.
pub fn generate_sequence(
    cfg: &GenConfig,
    out: &Path,
    index: u32,
    run: &RunOptions,
    commits: &BackgroundCommits,
) -> Result<(SequenceEntry, StageTimes), GenError> {
    let plan = SequencePlan::new(cfg, index)?;
    let path = out.join(sequence_file_name(index));
    let camera = camera_of(cfg);
    let (tx, rx) = crossbeam_channel::bounded::<Packet>(32);
    // Frame buffers the writer is done with, back to the simulator.
    let (recycle_tx, recycle_rx) = crossbeam_channel::bounded::<(Vec<u8>, Vec<f32>)>(4);
    let mut sim_timers = SimTimers::default();
    let (summary, writer_times) = std::thread::scope(|scope| {
        let writer = scope.spawn(|| write_packets(cfg, &path, &camera, rx, recycle_tx, run));
        let summary = simulate(
            cfg,
            &plan,
            &mut |p| tx.send(p).map_err(|_| GenError::WriterGone),
            &mut || recycle_rx.try_recv().unwrap_or_default(),
            &mut sim_timers,
        );
        drop(tx);
        let writer_result = writer.join().expect("the writer thread does not panic");
        (summary, writer_result)
    });
    // A failed writer is the root cause of the simulator's "writer gone", so report it first.
    let (summary, (sequence_writer, mut times)) = match (summary, writer_times) {
        (_, Err(e)) | (Err(e), Ok(_)) => return Err(e),
        (Ok(summary), Ok(writer)) => (summary, writer),
    };
    times.physics_s = sim_timers.physics_s;
    times.render_s = sim_timers.render_s;
    let record = SequenceRecord {
        index,
        world_seed: plan.world_seed,
        family: plan.world.family.name().to_string(),
        frames: summary.frames,
        duration_s: f64::from(summary.frames) / cfg.camera.rate_hz,
        ended_by_contact: summary.ended_by_contact,
        contact_time_s: summary.contact_time_s,
        contact_geom: summary.contact_geom,
        stats: summary.stats,
        config_hash: cfg.hash(),
        augmentation: None,
        import: None,
    };
    let metadata = BTreeMap::from([
        (
            "record".to_string(),
            serde_json::to_string(&record).expect("the record serialises"),
        ),
        (
            "config".to_string(),
            serde_json::to_string(&cfg.sequence_identity()).expect("a Value serialises"),
        ),
        ("seed".to_string(), cfg.seed.to_string()),
        (
            "versions".to_string(),
            serde_json::to_string(&versions()).expect("versions serialise"),
        ),
        ("world_mjcf".to_string(), plan.scene_mjcf(cfg)),
    ]);
    let t = Instant::now();
    let unsynced = sequence_writer.finish_unsynced(SEQUENCE_METADATA, metadata)?;
    times.write_s += t.elapsed().as_secs_f64();
    let name = sequence_file_name(index);
    let entry = SequenceEntry::written(name, &unsynced, record, cfg.sequences);
    // Synced and renamed on the commit thread while this one starts the next sequence.
    commits.push(unsynced);
    times.bytes = entry.bytes;
    Ok((entry, times))
}

/// The writer thread: PNG-encodes frames and writes every packet in arrival (= time) order,
/// handing each frame's buffers back on `recycle`.
fn write_packets(
    cfg: &GenConfig,
    path: &Path,
    camera: &PinholeCamera,
    rx: crossbeam_channel::Receiver<Packet>,
    recycle: crossbeam_channel::Sender<(Vec<u8>, Vec<f32>)>,
    run: &RunOptions,
) -> Result<(SequenceWriter, StageTimes), GenError> {
    let mut writer = SequenceWriter::create(path, &cfg.output.writer_options())?;
    let mut times = StageTimes::default();
    let mut png = Vec::with_capacity(4 << 20);
    let bfc = drone::body_from_camera_rotation();
    let bfc = bfc.quaternion();
    let body_from_camera = depthgen_datasets::writer::Transform {
        translation: cfg.camera.position_m,
        rotation: [bfc.w, bfc.i, bfc.j, bfc.k],
    };
    for packet in rx {
        match packet {
            Packet::Frame(f) => {
                let t = Instant::now();
                encode_png_rgb(
                    &f.rgb,
                    camera.width,
                    camera.height,
                    cfg.output.png,
                    &mut png,
                )
                .map_err(|e| GenError::Encode(e.to_string()))?;
                let t1 = Instant::now();
                times.encode_s += (t1 - t).as_secs_f64();
                writer.write_camera_frame(&CameraFrame {
                    time_ns: f.time_ns,
                    png: &png,
                    depth: &f.depth,
                    camera,
                    state: &f.state,
                    labels: &f.labels,
                    world_from_body: f.world_from_body,
                    body_from_camera,
                })?;
                times.write_s += t1.elapsed().as_secs_f64();
                times.frames += 1;
                (run.progress)(1);
                // Dropped instead when the simulator already holds enough spare buffers.
                let _ = recycle.try_send((f.rgb, f.depth));
            }
            Packet::Imu(t, imu) => writer.write_imu(t, &imu)?,
            Packet::Motors(t, m) => writer.write_motors(t, &m)?,
        }
    }
    Ok((writer, times))
}
