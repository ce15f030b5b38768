//! `depthgen slurm [OPTIONS] gen|fly ARGS...`: the command as a Slurm job array (one task per
//! shard) and its merge job, submitted with the cluster's own sbatch.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Parser as _};
use depthgen_slurm::{ArrayJob, JobKind, SbatchOptions};

#[derive(Debug, Args)]
#[command(
    after_help = "Examples:\n  depthgen slurm --tasks 16 --max-running 8 --partition cpu --time 2:00:00 gen --out data/big --sequences 400\n  depthgen slurm --tasks 10 --wait fly --out flights/eval --worlds 1000 --compare oracle,none\n  depthgen slurm --tasks 16 gen --out data/big --sequences 400     # again: submits only the tasks that did not finish\n\nThe job folder OUT.slurm/ beside OUT holds the scripts, the shards, logs/task-I.out and the done\nmarkers; the merge job (afterany) names any task that did not finish, then runs depthgen merge."
)]
pub struct SlurmArgs {
    /// Array tasks: shards of the job (gen: sequences round robin; fly: worlds round robin);
    /// with a recipe, each flying step (tuning and recorded rounds) as an array of N tasks.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    tasks: Option<u32>,
    /// At most this many tasks at once (sbatch --array=...%K).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    max_running: Option<u32>,
    /// sbatch --partition.
    #[arg(long)]
    partition: Option<String>,
    /// sbatch --time, per task (30, 2:00:00, 1-00:00:00).
    #[arg(long)]
    time: Option<String>,
    /// sbatch --gres (gpu:1).
    #[arg(long)]
    gres: Option<String>,
    /// sbatch --account.
    #[arg(long)]
    account: Option<String>,
    /// sbatch --cpus-per-task (also the task's --threads where the command takes it: pass it).
    #[arg(long)]
    cpus_per_task: Option<u32>,
    /// Another sbatch option for the tasks, verbatim (repeatable): --sbatch-arg=--mem=8G.
    #[arg(long, allow_hyphen_values = true)]
    sbatch_arg: Vec<String>,
    /// A recipe's training steps on this partition instead (a GPU partition).
    #[arg(long)]
    train_partition: Option<String>,
    /// A recipe's training steps with this --gres (gpu:1).
    #[arg(long)]
    train_gres: Option<String>,
    /// Wait for the merge job and exit with its result (else print the job ids and return).
    #[arg(long)]
    wait: bool,
    /// The job: `gen ARGS...` or `fly ARGS...` with its --out (no --shard: each task gets one).
    #[arg(
        required = true,
        trailing_var_arg = true,
        allow_hyphen_values = true,
        value_name = "gen|fly ARGS"
    )]
    command: Vec<String>,
}

/// The value of `flag` (`--out X` or `--out=X`) in the command and its arguments without it.
fn split_flag(args: &[String], flag: &str) -> anyhow::Result<(Option<PathBuf>, Vec<String>)> {
    let (mut value, mut rest) = (None, Vec::new());
    let mut it = args.iter();
    let prefix = format!("{flag}=");
    while let Some(a) = it.next() {
        if a == flag {
            value = Some(
                it.next()
                    .with_context(|| format!("{flag} needs a value"))?
                    .clone(),
            );
        } else if let Some(v) = a.strip_prefix(&prefix) {
            value = Some(v.to_string());
        } else {
            rest.push(a.clone());
        }
    }
    Ok((value.map(PathBuf::from), rest))
}

/// The job from the trailing command, checked by depthgen's own parser before anything is
/// submitted.
fn array_job(a: &SlurmArgs) -> anyhow::Result<ArrayJob> {
    let kind = match a.command[0].as_str() {
        "gen" => JobKind::Gen,
        "fly" => JobKind::Fly,
        other => anyhow::bail!("depthgen slurm runs gen, fly or recipe, not {other:?}"),
    };
    let tasks = a
        .tasks
        .context("--tasks N: how many array tasks (shards) the job runs as")?;
    let args = &a.command[1..];
    for flag in ["--shard", "--shards"] {
        if args
            .iter()
            .any(|x| x == flag || x.starts_with(&format!("{flag}=")))
        {
            anyhow::bail!("{flag}: depthgen slurm gives every task its own shard (set --tasks)");
        }
    }
    let mut full = vec!["depthgen".to_string()];
    full.extend(a.command.iter().cloned());
    super::Cli::try_parse_from(&full).map_err(|e| anyhow::anyhow!("the job's arguments: {e}"))?;
    let (out, args) = split_flag(args, "--out")?;
    let out = out.context("the job needs its --out (where the merged result goes)")?;
    let out = std::path::absolute(&out).with_context(|| format!("--out {}", out.display()))?;
    let (record, args) = split_flag(&args, "--record")?;
    let record = record
        .map(|r| std::path::absolute(&r).with_context(|| format!("--record {}", r.display())))
        .transpose()?;
    let program = std::env::current_exe().context("finding the depthgen binary")?;
    Ok(ArrayJob {
        kind,
        program,
        args,
        out,
        record,
        tasks,
    })
}

fn sbatch_options(a: &SlurmArgs) -> SbatchOptions {
    SbatchOptions {
        partition: a.partition.clone(),
        time: a.time.clone(),
        gres: a.gres.clone(),
        account: a.account.clone(),
        cpus_per_task: a.cpus_per_task,
        max_running: a.max_running,
        extra: a.sbatch_arg.clone(),
    }
}

pub fn run(a: &SlurmArgs) -> anyhow::Result<()> {
    if a.command[0] == "recipe" {
        return run_recipe(a);
    }
    let job = array_job(a)?;
    let options = sbatch_options(a);
    let folder = depthgen_slurm::prepare(&job)?;
    let submission = depthgen_slurm::submit(&folder, &options).context("submitting to Slurm")?;
    let line = serde_json::json!({
        "job_folder": folder.root,
        "array_job": submission.array,
        "tasks": submission.tasks,
        "merge_job": submission.merge,
        "logs": folder.root.join("logs"),
    });
    outln!("{line}");
    if submission.array.is_none() && submission.merge.is_none() {
        eprintln!(
            "every task and the merge finished before: {}",
            job.out.display()
        );
        return Ok(());
    }
    if a.wait {
        depthgen_slurm::wait(&folder, &submission, std::time::Duration::from_millis(500))?;
        eprintln!("merged into {}", job.out.display());
    }
    Ok(())
}

/// `depthgen slurm recipe FILE --out DIR ...`: every unfinished step of the recipe as one job
/// (`depthgen recipe ... --step NAME`), chained afterok (training on `--train-partition` /
/// `--train-gres` when given; with `--tasks`, flying steps as arrays), then the report job.
fn run_recipe(a: &SlurmArgs) -> anyhow::Result<()> {
    use depthgen_slurm::chain::ChainFolder;
    let args = recipe_args(a)?;
    let statuses = super::recipe::step_status(&args)?;
    let program = std::env::current_exe().context("finding the depthgen binary")?;
    let out = std::path::absolute(args.out()).context("the recipe's --out")?;
    let mut root = out.as_os_str().to_os_string();
    root.push(".slurm");
    let folder = ChainFolder { root: root.into() };
    let _ = std::fs::remove_file(folder.done_marker("report"));
    let steps = recipe_chain(a, &statuses, &folder.root, &program)?;
    let ids = depthgen_slurm::chain::submit_chain(&folder, &steps, None)
        .context("submitting to Slurm")?;
    let jobs: Vec<serde_json::Value> = steps
        .iter()
        .zip(&ids)
        .map(|(s, id)| serde_json::json!({"step": s.name, "job": id}))
        .collect();
    let line = serde_json::json!({
        "job_folder": folder.root,
        "jobs": jobs,
        "skipped": statuses.iter().filter(|s| s.done).map(|s| s.name.clone()).collect::<Vec<_>>(),
    });
    outln!("{line}");
    if !a.wait {
        return Ok(());
    }
    depthgen_slurm::wait_for_jobs(&ids, std::time::Duration::from_millis(500))?;
    if folder.done_marker("report").exists() {
        eprintln!(
            "the recipe finished: {}",
            args.out().join("report.md").display()
        );
        return Ok(());
    }
    Err(recipe_failure(&folder, &args))
}

/// The trailing `recipe FILE --out DIR ...`, parsed by depthgen's own parser (no `--step`: each
/// job gets its own).
fn recipe_args(a: &SlurmArgs) -> anyhow::Result<super::recipe::RecipeArgs> {
    if a.command
        .iter()
        .any(|x| x == "--step" || x.starts_with("--step="))
    {
        anyhow::bail!("--step: depthgen slurm submits every step itself");
    }
    let mut full = vec!["depthgen".to_string()];
    full.extend(a.command.iter().cloned());
    let cli = super::Cli::try_parse_from(&full)
        .map_err(|e| anyhow::anyhow!("the recipe's arguments: {e}"))?;
    match cli.command {
        super::Command::Recipe(args) => Ok(args),
        _ => anyhow::bail!("depthgen slurm recipe: expected `recipe FILE --out DIR ...`"),
    }
}

/// The jobs of the unfinished steps, in order, then the report job.
fn recipe_chain(
    a: &SlurmArgs,
    statuses: &[super::recipe::StepStatus],
    root: &std::path::Path,
    program: &std::path::Path,
) -> anyhow::Result<Vec<depthgen_slurm::chain::ChainStep>> {
    use depthgen_slurm::chain::ChainStep;
    let options = sbatch_options(a);
    let train = SbatchOptions {
        partition: a
            .train_partition
            .clone()
            .or_else(|| options.partition.clone()),
        gres: a.train_gres.clone().or_else(|| options.gres.clone()),
        ..options.clone()
    };
    let command = |extra: &[&str]| -> Vec<String> {
        let mut c = vec![program.display().to_string()];
        c.extend(a.command.iter().cloned());
        c.extend(extra.iter().map(ToString::to_string));
        c
    };
    let job = |name: &str, command: Vec<String>, options: &SbatchOptions| ChainStep {
        name: name.to_string(),
        command,
        options: options.clone(),
        array: None,
        then: Vec::new(),
    };
    let mut steps: Vec<ChainStep> = Vec::new();
    for s in statuses.iter().filter(|s| !s.done) {
        if let (Some(tasks), "fly") = (a.tasks, s.command.as_str()) {
            let adopt = command(&["--adopt-step", &s.name]);
            let array = (tasks, a.max_running);
            steps.extend(flying_step_as_array(
                s, array, root, program, adopt, &options,
            )?);
            continue;
        }
        let opts = if s.command == "train" {
            &train
        } else {
            &options
        };
        steps.push(job(&s.name, command(&["--step", &s.name]), opts));
    }
    steps.push(job("report", command(&[]), &options));
    Ok(steps)
}

/// Why a waited-for recipe did not finish: its first unfinished step and that step's log (an
/// array step's task logs when its merge never ran).
fn recipe_failure(
    folder: &depthgen_slurm::chain::ChainFolder,
    args: &super::recipe::RecipeArgs,
) -> anyhow::Error {
    let failed = match super::recipe::step_status(args) {
        Ok(statuses) => statuses
            .iter()
            .find(|s| !s.done)
            .map_or("report".to_string(), |s| s.name.clone()),
        Err(e) => return e,
    };
    let logs = folder.root.join("logs");
    let task_log = logs.join(format!("{failed}-tasks-0.out"));
    let log = if task_log.exists() && !folder.log(&failed).exists() {
        format!(
            "its task logs {}",
            logs.join(format!("{failed}-tasks-I.out")).display()
        )
    } else {
        format!("its log {}", folder.log(&failed).display())
    };
    anyhow::anyhow!(
        "step {failed} did not finish (the steps after it were cancelled): see {log}; the same command resubmits from there"
    )
}

/// A recipe's flying step as an array of `tasks` shards (`fly ... --shard I/N` into
/// `ROOT/NAME/shard-I`, recording into `ROOT/NAME/record-I`), then a job that merges the flights
/// (and the recording) into the step's own `--out` (`--record`) and records the step as
/// finished (`recipe ... --adopt-step NAME`), so the recipe goes on as after a local run.
fn flying_step_as_array(
    step: &super::recipe::StepStatus,
    (tasks, max_running): (u32, Option<u32>),
    root: &std::path::Path,
    program: &std::path::Path,
    adopt: Vec<String>,
    options: &SbatchOptions,
) -> anyhow::Result<Vec<depthgen_slurm::chain::ChainStep>> {
    use depthgen_slurm::sh_quote;
    let (out, rest) = split_flag(&step.argv[1..], "--out")?;
    let out = out.with_context(|| format!("step {}: a fly step without --out", step.name))?;
    let (record, rest) = split_flag(&rest, "--record")?;
    let dir = root.join(&step.name);
    let q = |p: &std::path::Path| sh_quote(&p.display().to_string());
    let mut line = vec![q(program), "fly".to_string()];
    line.extend(rest.iter().map(|a| sh_quote(a)));
    line.push(format!("--out {}/shard-\"$SLURM_ARRAY_TASK_ID\"", q(&dir)));
    if record.is_some() {
        line.push(format!(
            "--record {}/record-\"$SLURM_ARRAY_TASK_ID\"",
            q(&dir)
        ));
    }
    line.push(format!("--shard \"$SLURM_ARRAY_TASK_ID/{tasks}\" --quiet"));
    let all: Vec<u32> = (0..tasks).collect();
    let p = program.display().to_string();
    let merge = |kind: &str, to: &std::path::Path| -> Vec<String> {
        let mut c = vec![p.clone(), "merge".to_string()];
        c.extend((0..tasks).map(|t| dir.join(format!("{kind}-{t}")).display().to_string()));
        c.extend(["--out".to_string(), to.display().to_string()]);
        c
    };
    let mut then = Vec::new();
    if let Some(rec) = &record {
        then.push(merge("record", rec));
    }
    then.push(adopt);
    Ok(vec![
        depthgen_slurm::chain::ChainStep {
            name: format!("{}-tasks", step.name),
            command: vec![line.join(" ")],
            options: options.clone(),
            array: Some(depthgen_slurm::array_spec(&all, max_running)),
            then: Vec::new(),
        },
        depthgen_slurm::chain::ChainStep {
            name: step.name.clone(),
            command: merge("shard", &out),
            options: options.clone(),
            array: None,
            then,
        },
    ])
}
