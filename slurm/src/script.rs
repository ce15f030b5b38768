//! The two batch scripts of a job and the array spec: plain bash, every path and argument
//! single-quoted, so a script runs the same command wherever the node starts it.

use super::JobFolder;

/// `s` as one bash word: single-quoted, each `'` as `'\''`.
pub fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn q(path: &std::path::Path) -> String {
    sh_quote(&path.display().to_string())
}

/// The `--array` value for `tasks` (sorted, distinct): runs of consecutive ids as `a-b`, joined
/// by commas, with `%K` to run at most K at once.
pub fn array_spec(tasks: &[u32], max_running: Option<u32>) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < tasks.len() {
        let start = tasks[i];
        let mut end = start;
        while i + 1 < tasks.len() && tasks[i + 1] == end + 1 {
            i += 1;
            end = tasks[i];
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
        i += 1;
    }
    let mut spec = parts.join(",");
    if let Some(k) = max_running {
        spec.push_str(&format!("%{k}"));
    }
    spec
}

/// One array task: the command on shard `$SLURM_ARRAY_TASK_ID` of N into its own folder, then
/// its done marker (written only when the command succeeded, by a rename).
pub(super) fn task_script(f: &JobFolder) -> String {
    let job = &f.job;
    let mut args: Vec<String> = job.args.iter().map(|a| sh_quote(a)).collect();
    if job.record.is_some() {
        args.push("--record \"$root/record-$task\"".into());
    }
    format!(
        "#!/bin/bash\n\
         # depthgen slurm: one task of `depthgen {kind}` as a {n}-task array (written by depthgen).\n\
         set -euo pipefail\n\
         root={root}\n\
         task=\"${{SLURM_ARRAY_TASK_ID:?run as an array task: sbatch --array}}\"\n\
         echo \"depthgen slurm: task $task of {n} on $(hostname) at $(date -u +%FT%TZ)\"\n\
         {program} {kind} {args} --out \"$root/shard-$task\" --shard \"$task/{n}\"\n\
         : > \"$root/done/task-$task.tmp\"\n\
         mv \"$root/done/task-$task.tmp\" \"$root/done/task-$task\"\n",
        kind = job.kind.name(),
        n = job.tasks,
        root = q(&f.root),
        program = q(&job.program),
        args = args.join(" "),
    )
}

/// The merge job: every task's marker checked (the missing ones named with their logs), then
/// `depthgen merge` of the shard folders into the output, then the merge's marker.
pub(super) fn merge_script(f: &JobFolder) -> String {
    let job = &f.job;
    let shards: Vec<String> = (0..job.tasks).map(|t| q(&f.shard(t))).collect();
    let record = match &job.record {
        Some(dir) => {
            let shards: Vec<String> = (0..job.tasks).map(|t| q(&f.record_shard(t))).collect();
            format!(
                "{} merge {} --out {}\n",
                q(&job.program),
                shards.join(" "),
                q(dir)
            )
        }
        None => String::new(),
    };
    format!(
        "#!/bin/bash\n\
         # depthgen slurm: the merge of `depthgen {kind}`'s {n} tasks (written by depthgen).\n\
         set -uo pipefail\n\
         root={root}\n\
         out={out}\n\
         missing=0\n\
         for task in $(seq 0 {last}); do\n  \
           if [ ! -e \"$root/done/task-$task\" ]; then\n    \
             echo \"depthgen slurm: task $task of {n} did not finish: see its log $root/logs/task-$task.out\" >&2\n    \
             missing=$((missing + 1))\n  \
           fi\n\
         done\n\
         if [ \"$missing\" -gt 0 ]; then\n  \
           echo \"depthgen slurm: $missing of {n} tasks did not finish; the same depthgen slurm command resubmits only them\" >&2\n  \
           exit 1\n\
         fi\n\
         set -e\n\
         {program} merge {shards} --out \"$out\"\n\
         {record}\
         : > \"$root/done/merge.tmp\"\n\
         mv \"$root/done/merge.tmp\" \"$root/done/merge\"\n\
         echo \"depthgen slurm: merged {n} tasks into $out\"\n",
        kind = job.kind.name(),
        n = job.tasks,
        last = job.tasks - 1,
        root = q(&f.root),
        out = q(&job.out),
        program = q(&job.program),
        shards = shards.join(" "),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ArrayJob, JobKind};
    use std::path::PathBuf;

    #[test]
    fn array_specs_join_runs_of_ids() {
        assert_eq!(array_spec(&[0, 1, 2, 3], Some(2)), "0-3%2");
        assert_eq!(array_spec(&[1, 3, 4, 5, 9], None), "1,3-5,9");
        assert_eq!(array_spec(&[7], None), "7");
    }

    #[test]
    fn quoting_survives_quotes_spaces_and_dollars() {
        assert_eq!(sh_quote("a b"), "'a b'");
        assert_eq!(sh_quote("it's $HOME"), r"'it'\''s $HOME'");
        let out = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!("printf %s {}", sh_quote("it's `x` $y \"z\"")))
            .output()
            .unwrap();
        assert_eq!(String::from_utf8_lossy(&out.stdout), "it's `x` $y \"z\"");
    }

    #[test]
    fn the_task_script_runs_its_shard_into_its_own_folder() {
        let f = JobFolder {
            root: PathBuf::from("/data/d 1.slurm"),
            job: ArrayJob {
                kind: JobKind::Gen,
                program: PathBuf::from("/opt/depthgen"),
                args: vec!["--sequences".into(), "40".into()],
                out: PathBuf::from("/data/d 1"),
                record: None,
                tasks: 4,
            },
        };
        let s = task_script(&f);
        assert!(
            s.contains("root='/data/d 1.slurm'\n") && s.contains("'/opt/depthgen' gen '--sequences' '40' --out \"$root/shard-$task\" --shard \"$task/4\""),
            "{s}"
        );
        let m = merge_script(&f);
        assert!(m.contains("for task in $(seq 0 3)"), "{m}");
        assert!(m.contains("'/opt/depthgen' merge '/data/d 1.slurm/shard-0' '/data/d 1.slurm/shard-1' '/data/d 1.slurm/shard-2' '/data/d 1.slurm/shard-3' --out \"$out\""), "{m}");
        assert!(m.contains("out='/data/d 1'\n"), "{m}");
    }
}
