//! depthgen's embarrassingly parallel jobs (`gen`, `fly`) as Slurm job arrays, through the
//! cluster's own CLI (`sbatch`, `squeue`): one array task per shard (`--shard I/N` into its own
//! folder), then a merge job (`--dependency=afterany`) that checks every task left its done
//! marker, names the ones that did not with their logs, and runs `depthgen merge`. Everything
//! lives in the job folder `OUT.slurm/` beside the output; a rerun of the same job submits only
//! the tasks without a marker (a task killed by the scheduler resumes from what it committed).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

pub mod chain;
mod script;

pub use script::{array_spec, sh_quote};

/// What can go wrong preparing, submitting or waiting for a job.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("{program} failed ({status}): {stderr}")]
    Command {
        program: String,
        status: String,
        stderr: String,
    },
    #[error("the merge job {job} failed; its log {log}:\n{tail}")]
    MergeFailed {
        job: String,
        log: PathBuf,
        tail: String,
    },
}

fn io(path: &Path, source: std::io::Error) -> SlurmError {
    SlurmError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Which depthgen command the array runs, and how its shards merge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    Gen,
    Fly,
}

impl JobKind {
    pub fn name(self) -> &'static str {
        match self {
            JobKind::Gen => "gen",
            JobKind::Fly => "fly",
        }
    }
}

/// One job: `program KIND ARGS --out SHARD --shard I/N` per task, merged into `out`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArrayJob {
    pub kind: JobKind,
    /// The depthgen binary the tasks run (an absolute path every node sees).
    pub program: PathBuf,
    /// The command's arguments without `--out` and `--shard`.
    pub args: Vec<String>,
    /// Where the merged result goes.
    pub out: PathBuf,
    /// `fly --record DIR`: where the merged recording goes (each task records into its own
    /// folder, `OUT.slurm/record-I`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
    pub tasks: u32,
}

/// The scheduler settings passed through to every `sbatch`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SbatchOptions {
    pub partition: Option<String>,
    /// Wall-clock limit per task, as sbatch takes it (`30`, `2:00:00`, `1-00:00:00`).
    pub time: Option<String>,
    pub gres: Option<String>,
    pub account: Option<String>,
    pub cpus_per_task: Option<u32>,
    /// At most this many array tasks at once (`--array=...%K`).
    pub max_running: Option<u32>,
    /// More `sbatch` options, verbatim (`--qos=high`, `--mem=8G`).
    pub extra: Vec<String>,
}

impl SbatchOptions {
    /// The options as sbatch arguments, checked: one line each, options only.
    fn args(&self) -> Result<Vec<String>, SlurmError> {
        let mut out = Vec::new();
        let named = [
            ("--partition", &self.partition),
            ("--time", &self.time),
            ("--gres", &self.gres),
            ("--account", &self.account),
        ];
        for (flag, value) in named {
            if let Some(v) = value {
                out.push(format!("{flag}={v}"));
            }
        }
        if let Some(c) = self.cpus_per_task {
            out.push(format!("--cpus-per-task={c}"));
        }
        out.extend(self.extra.iter().cloned());
        for a in &out {
            if a.contains(['\n', '\r', '\0']) || !a.starts_with('-') {
                return Err(SlurmError::Invalid(format!(
                    "sbatch option {a:?}: expected one line starting with -"
                )));
            }
        }
        Ok(out)
    }
}

/// The job folder `OUT.slurm/`: the job's record, its two scripts, the task shards, the logs and
/// the done markers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobFolder {
    pub root: PathBuf,
    pub job: ArrayJob,
}

impl JobFolder {
    pub fn task_script(&self) -> PathBuf {
        self.root.join("task.sh")
    }
    pub fn merge_script(&self) -> PathBuf {
        self.root.join("merge.sh")
    }
    pub fn shard(&self, task: u32) -> PathBuf {
        self.root.join(format!("shard-{task}"))
    }
    pub fn record_shard(&self, task: u32) -> PathBuf {
        self.root.join(format!("record-{task}"))
    }
    pub fn task_log(&self, task: u32) -> PathBuf {
        self.root.join("logs").join(format!("task-{task}.out"))
    }
    pub fn merge_log(&self) -> PathBuf {
        self.root.join("logs").join("merge.out")
    }
    pub fn done_marker(&self, task: u32) -> PathBuf {
        self.root.join("done").join(format!("task-{task}"))
    }
    pub fn merged_marker(&self) -> PathBuf {
        self.root.join("done").join("merge")
    }

    /// The tasks that have not left their done marker.
    pub fn pending_tasks(&self) -> Vec<u32> {
        (0..self.job.tasks)
            .filter(|&t| !self.done_marker(t).exists())
            .collect()
    }

    /// Whether the merge finished.
    pub fn merged(&self) -> bool {
        self.merged_marker().exists()
    }
}

/// The job folder of `job` (`OUT.slurm` beside `OUT`), created with its record and scripts, or
/// the same job's folder from an earlier submission; another job's is refused.
pub fn prepare(job: &ArrayJob) -> Result<JobFolder, SlurmError> {
    if job.tasks == 0 || job.tasks > 100_000 {
        return Err(SlurmError::Invalid(format!(
            "--tasks {}: expected 1 to 100000",
            job.tasks
        )));
    }
    let mut root = job.out.as_os_str().to_os_string();
    root.push(".slurm");
    let folder = JobFolder {
        root: PathBuf::from(root),
        job: job.clone(),
    };
    for dir in ["logs", "done"] {
        let d = folder.root.join(dir);
        std::fs::create_dir_all(&d).map_err(|e| io(&d, e))?;
    }
    let record = folder.root.join("job.json");
    let text = serde_json::to_string_pretty(job).map_err(|e| SlurmError::Invalid(e.to_string()))?;
    match std::fs::read_to_string(&record) {
        Ok(old) if old == text => {}
        Ok(_) => {
            return Err(SlurmError::Invalid(format!(
                "{} holds another job (other arguments or task count): remove {} or choose another --out",
                record.display(),
                folder.root.display()
            )));
        }
        Err(_) => write_atomic(&record, &text)?,
    }
    write_atomic(&folder.task_script(), &script::task_script(&folder))?;
    write_atomic(&folder.merge_script(), &script::merge_script(&folder))?;
    Ok(folder)
}

/// Writes `text` to `path` through a temporary name and a rename.
fn write_atomic(path: &Path, text: &str) -> Result<(), SlurmError> {
    let mut tmp = path.as_os_str().to_os_string();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, text).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

/// The job ids of a submission.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Submission {
    /// The array job, when any task was pending.
    pub array: Option<String>,
    /// The tasks it runs.
    pub tasks: Vec<u32>,
    /// The merge job, when the merge had not finished.
    pub merge: Option<String>,
}

/// Submits the pending tasks as one array and the merge after it (`afterany`: the merge job
/// runs when the array ends however it ends, and fails naming the tasks that did not finish).
pub fn submit(folder: &JobFolder, options: &SbatchOptions) -> Result<Submission, SlurmError> {
    let opts = options.args()?;
    let tasks = folder.pending_tasks();
    let name = format!("depthgen-{}", folder.job.kind.name());
    let array = if tasks.is_empty() {
        None
    } else {
        let mut args = vec![
            "--parsable".to_string(),
            format!("--job-name={name}"),
            format!("--array={}", array_spec(&tasks, options.max_running)),
            format!(
                "--output={}",
                folder.root.join("logs").join("task-%a.out").display()
            ),
        ];
        args.extend(opts.iter().cloned());
        args.push(folder.task_script().display().to_string());
        Some(sbatch(&args)?)
    };
    if folder.merged() {
        return Ok(Submission {
            array,
            tasks,
            merge: None,
        });
    }
    let mut args = vec![
        "--parsable".to_string(),
        format!("--job-name={name}-merge"),
        format!("--output={}", folder.merge_log().display()),
    ];
    if let Some(id) = &array {
        args.push(format!("--dependency=afterany:{id}"));
    }
    // The merge is one process: the partition and account, not the tasks' resources.
    args.extend(
        opts.iter()
            .filter(|a| a.starts_with("--partition") || a.starts_with("--account"))
            .cloned(),
    );
    args.push(folder.merge_script().display().to_string());
    let merge = Some(sbatch(&args)?);
    Ok(Submission {
        array,
        tasks,
        merge,
    })
}

/// `sbatch ARGS --parsable`: the job id (the part before `;cluster`).
fn sbatch(args: &[String]) -> Result<String, SlurmError> {
    let out = run("sbatch", args)?;
    let id = out.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        return Err(SlurmError::Invalid(format!(
            "sbatch printed {out:?}, expected a job id"
        )));
    }
    Ok(id)
}

/// The Slurm command `program` (`$SLURM_BIN_DIR/program` when set), its stdout.
fn run(program: &str, args: &[String]) -> Result<String, SlurmError> {
    let path = std::env::var_os("SLURM_BIN_DIR").map_or_else(
        || PathBuf::from(program),
        |d| PathBuf::from(d).join(program),
    );
    let out = Command::new(&path)
        .args(args)
        .output()
        .map_err(|e| io(&path, e))?;
    if !out.status.success() {
        return Err(SlurmError::Command {
            program: program.into(),
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Waits until the jobs `ids` have left the queue (`squeue`, every `poll`).
pub fn wait_for_jobs(ids: &[String], poll: std::time::Duration) -> Result<(), SlurmError> {
    if ids.is_empty() {
        return Ok(());
    }
    let list = ids.join(",");
    loop {
        let queued = run(
            "squeue",
            &[
                "-h".into(),
                "-o".into(),
                "%i".into(),
                "-j".into(),
                list.clone(),
            ],
        );
        match queued {
            Ok(text) if text.trim().is_empty() => return Ok(()),
            // squeue refuses ids that have left the queue altogether ("Invalid job id").
            Err(SlurmError::Command { stderr, .. }) if stderr.contains("Invalid job id") => {
                return Ok(());
            }
            Ok(_) => std::thread::sleep(poll),
            Err(e) => return Err(e),
        }
    }
}

/// Waits until the submission's jobs have left the queue (`squeue`, every `poll`), then says
/// whether the merge finished: an error with the merge log's end when it did not.
pub fn wait(
    folder: &JobFolder,
    submission: &Submission,
    poll: std::time::Duration,
) -> Result<(), SlurmError> {
    let ids: Vec<String> = [&submission.array, &submission.merge]
        .into_iter()
        .flatten()
        .cloned()
        .collect();
    wait_for_jobs(&ids, poll)?;
    if folder.merged() {
        return Ok(());
    }
    let log = folder.merge_log();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let tail: Vec<&str> = text.lines().rev().take(20).collect();
    Err(SlurmError::MergeFailed {
        job: submission.merge.clone().unwrap_or_default(),
        log,
        tail: tail.into_iter().rev().collect::<Vec<_>>().join("\n"),
    })
}
