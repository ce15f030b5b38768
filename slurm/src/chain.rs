//! A chain of single jobs, each after the one before (`--dependency=afterok`, dependents
//! cancelled when one fails: `--kill-on-invalid-dep=yes`): the recipe's steps on Slurm. Each
//! job leaves its done marker `ROOT/done/NAME` only when its command succeeded.

use std::path::{Path, PathBuf};

use super::{SbatchOptions, SlurmError, sbatch, script::sh_quote};

/// One job of a chain: its name (a plain name: the log and marker are named after it), the
/// command line and its scheduler settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChainStep {
    pub name: String,
    pub command: Vec<String>,
    pub options: SbatchOptions,
    /// An array step: `--array` spec, and `command` is one bash line run as each task (it may
    /// use `$SLURM_ARRAY_TASK_ID`; logs `NAME-I.out`, no done marker: the next step waits for
    /// every task to succeed).
    pub array: Option<String>,
    /// Commands run after `command` in the same job (each must succeed).
    pub then: Vec<Vec<String>>,
}

/// Where a chain keeps its logs and markers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChainFolder {
    pub root: PathBuf,
}

impl ChainFolder {
    pub fn log(&self, name: &str) -> PathBuf {
        self.root.join("logs").join(format!("{name}.out"))
    }
    pub fn done_marker(&self, name: &str) -> PathBuf {
        self.root.join("done").join(name)
    }
}

fn plain(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && !name.starts_with('.')
}

/// The job's shell command: the step's command, then its marker by a rename (an array step's
/// line as it is).
fn wrapped(folder: &ChainFolder, step: &ChainStep) -> String {
    if step.array.is_some() {
        return format!("set -e; {}", step.command.join(" "));
    }
    let quoted = |c: &[String]| c.iter().map(|a| sh_quote(a)).collect::<Vec<_>>().join(" ");
    let commands: Vec<String> = std::iter::once(&step.command)
        .chain(&step.then)
        .map(|c| quoted(c))
        .collect();
    let marker = folder.done_marker(&step.name).display().to_string();
    let tmp = format!("{marker}.tmp");
    format!(
        "set -e; {}; : > {}; mv {} {}",
        commands.join("; "),
        sh_quote(&tmp),
        sh_quote(&tmp),
        sh_quote(&marker)
    )
}

/// Submits `steps` in order, each after the one before (the first after `after`, when given);
/// the job ids in order.
pub fn submit_chain(
    folder: &ChainFolder,
    steps: &[ChainStep],
    after: Option<&str>,
) -> Result<Vec<String>, SlurmError> {
    for dir in ["logs", "done"] {
        let d = folder.root.join(dir);
        std::fs::create_dir_all(&d).map_err(|e| super::io(&d, e))?;
    }
    let mut ids: Vec<String> = Vec::with_capacity(steps.len());
    let cwd = std::env::current_dir().map_err(|e| super::io(Path::new("."), e))?;
    for step in steps {
        if !plain(&step.name) {
            return Err(SlurmError::Invalid(format!(
                "step name {:?}: expected letters, digits, - _ .",
                step.name
            )));
        }
        let log = match &step.array {
            Some(_) => folder
                .root
                .join("logs")
                .join(format!("{}-%a.out", step.name)),
            None => folder.log(&step.name),
        };
        let mut args = vec![
            "--parsable".to_string(),
            format!("--job-name=depthgen-{}", step.name),
            format!("--output={}", log.display()),
            format!("--chdir={}", cwd.display()),
            "--kill-on-invalid-dep=yes".to_string(),
        ];
        if let Some(prev) = ids.last().map(String::as_str).or(after) {
            args.push(format!("--dependency=afterok:{prev}"));
        }
        if let Some(spec) = &step.array {
            args.push(format!("--array={spec}"));
        }
        args.extend(step.options.args()?);
        args.push(format!("--wrap={}", wrapped(folder, step)));
        ids.push(sbatch(&args)?);
    }
    Ok(ids)
}

/// The first of `names` without its done marker.
pub fn first_unfinished<'a>(folder: &ChainFolder, names: &'a [String]) -> Option<&'a str> {
    names
        .iter()
        .find(|n| !folder.done_marker(n).exists())
        .map(String::as_str)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_runs_its_command_then_leaves_its_marker() {
        let dir = tempfile::tempdir().unwrap();
        let folder = ChainFolder {
            root: dir.path().to_path_buf(),
        };
        std::fs::create_dir_all(dir.path().join("done")).unwrap();
        let step = |cmd: &[&str]| ChainStep {
            name: "s1".into(),
            command: cmd.iter().map(ToString::to_string).collect(),
            options: SbatchOptions::default(),
            array: None,
            then: Vec::new(),
        };
        let run = |s: &ChainStep| {
            std::process::Command::new("bash")
                .arg("-c")
                .arg(wrapped(&folder, s))
                .status()
                .unwrap()
        };
        assert!(!run(&step(&["false"])).success());
        assert!(
            !folder.done_marker("s1").exists(),
            "a failed command leaves no marker"
        );
        assert!(run(&step(&["printf", "%s", "it's"])).success());
        assert!(folder.done_marker("s1").exists());
        assert!(!plain("../x") && !plain(".hidden") && plain("train-r0"));
    }
}
