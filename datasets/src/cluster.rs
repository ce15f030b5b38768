//! `--shard auto`: a job's shard from the array index its cluster engine sets, so one array
//! script serves every task: Slurm job arrays, Kubernetes Indexed Jobs, AWS Batch and Google
//! Cloud Batch array jobs. The engine schedules; depthgen only reads where a task stands.

use crate::manifest::Shard;

/// One engine's view of the task: its name (for messages), index and count (when it says).
#[derive(Debug, Clone, PartialEq, Eq)]
struct EngineTask {
    engine: &'static str,
    index: u32,
    count: Option<u32>,
}

fn number(env: &dyn Fn(&str) -> Option<String>, key: &str) -> Result<Option<u32>, String> {
    env(key)
        .map(|v| {
            v.trim()
                .parse::<u32>()
                .map_err(|_| format!("{key}={v:?}: expected a whole number"))
        })
        .transpose()
}

/// Slurm: `SLURM_ARRAY_TASK_ID` within `SLURM_ARRAY_TASK_MIN..=MAX` by `STEP`; the count from
/// `SLURM_ARRAY_TASK_COUNT`, else from min, max and step.
fn slurm(env: &dyn Fn(&str) -> Option<String>) -> Result<Option<EngineTask>, String> {
    let Some(id) = number(env, "SLURM_ARRAY_TASK_ID")? else {
        return Ok(None);
    };
    let min = number(env, "SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
    let step = number(env, "SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
    if id < min || (id - min) % step != 0 {
        return Err(format!(
            "SLURM_ARRAY_TASK_ID={id} is not on the array's grid (min {min}, step {step})"
        ));
    }
    let from_range = number(env, "SLURM_ARRAY_TASK_MAX")?
        .filter(|max| *max >= min)
        .map(|max| (max - min) / step + 1);
    let count = number(env, "SLURM_ARRAY_TASK_COUNT")?;
    if let (Some(c), Some(r)) = (count, from_range)
        && c != r
    {
        return Err(format!(
            "SLURM_ARRAY_TASK_COUNT={c} but SLURM_ARRAY_TASK_MIN/MAX/STEP give {r} tasks (an array with gaps, e.g. --array=0,3,7, cannot shard round robin)"
        ));
    }
    Ok(Some(EngineTask {
        engine: "Slurm (SLURM_ARRAY_TASK_ID)",
        index: (id - min) / step,
        count: count.or(from_range),
    }))
}

/// The engines whose variables are set, each read.
fn engine_tasks(env: &dyn Fn(&str) -> Option<String>) -> Result<Vec<EngineTask>, String> {
    let mut tasks: Vec<EngineTask> = slurm(env)?.into_iter().collect();
    for (engine, index_key, count_key) in [
        (
            "Kubernetes Indexed Job (JOB_COMPLETION_INDEX)",
            "JOB_COMPLETION_INDEX",
            None,
        ),
        (
            "AWS Batch (AWS_BATCH_JOB_ARRAY_INDEX)",
            "AWS_BATCH_JOB_ARRAY_INDEX",
            None,
        ),
        (
            "Google Cloud Batch (BATCH_TASK_INDEX)",
            "BATCH_TASK_INDEX",
            Some("BATCH_TASK_COUNT"),
        ),
    ] {
        if let Some(index) = number(env, index_key)? {
            let count = match count_key {
                Some(key) => number(env, key)?,
                None => None,
            };
            tasks.push(EngineTask {
                engine,
                index,
                count,
            });
        }
    }
    Ok(tasks)
}

/// The shard of this task from the engine's environment (`env`: the process environment, or a
/// test's), with `shards` (`--shards N`) as the count where the engine gives none (Kubernetes,
/// AWS Batch) and checked against it where it does. Refused naming the variables when no engine
/// is set, when two disagree, or when the index is not below the count.
pub fn shard_from_env(
    env: &dyn Fn(&str) -> Option<String>,
    shards: Option<u32>,
) -> Result<Shard, String> {
    let tasks = engine_tasks(env)?;
    let Some(first) = tasks.first() else {
        return Err("--shard auto: no array index in the environment (expected SLURM_ARRAY_TASK_ID, JOB_COMPLETION_INDEX, AWS_BATCH_JOB_ARRAY_INDEX or BATCH_TASK_INDEX); give --shard I/N".into());
    };
    let count = match (first.count, shards) {
        (Some(c), Some(n)) if c != n => {
            return Err(format!(
                "--shards {n} but {} says the array has {c} tasks",
                first.engine
            ));
        }
        (Some(c), _) | (None, Some(c)) => c,
        (None, None) => {
            return Err(format!(
                "--shard auto: {} gives the index but not the count: add --shards N",
                first.engine
            ));
        }
    };
    for other in &tasks[1..] {
        if other.index != first.index || other.count.is_some_and(|c| c != count) {
            return Err(format!(
                "--shard auto: {} and {} disagree (index {} / {}): unset one",
                first.engine, other.engine, first.index, other.index
            ));
        }
    }
    if count == 0 || first.index >= count {
        return Err(format!(
            "--shard auto: index {} of {count} tasks from {}: expected an index below the count",
            first.index, first.engine
        ));
    }
    Ok(Shard {
        index: first.index,
        count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env_of<'a>(pairs: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            pairs
                .iter()
                .find(|(key, _)| *key == k)
                .map(|(_, v)| v.to_string())
        }
    }

    fn shard(pairs: &[(&str, &str)], shards: Option<u32>) -> Result<Shard, String> {
        shard_from_env(&env_of(pairs), shards)
    }

    #[test]
    fn each_engine_gives_the_index_and_count_it_knows() {
        let s = |index, count| Ok(Shard { index, count });
        // sbatch --array=0-3: task 2 of 4.
        let slurm = [
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "3"),
        ];
        assert_eq!(shard(&slurm, None), s(2, 4));
        // --array=10-40:10 without a count variable: task 30 is index 2 of 4.
        let stepped = [
            ("SLURM_ARRAY_TASK_ID", "30"),
            ("SLURM_ARRAY_TASK_MIN", "10"),
            ("SLURM_ARRAY_TASK_MAX", "40"),
            ("SLURM_ARRAY_TASK_STEP", "10"),
        ];
        assert_eq!(shard(&stepped, None), s(2, 4));
        assert_eq!(shard(&[("JOB_COMPLETION_INDEX", "1")], Some(3)), s(1, 3));
        assert_eq!(
            shard(&[("AWS_BATCH_JOB_ARRAY_INDEX", "0")], Some(2)),
            s(0, 2)
        );
        assert_eq!(
            shard(
                &[("BATCH_TASK_INDEX", "5"), ("BATCH_TASK_COUNT", "6")],
                None
            ),
            s(5, 6)
        );
        // The same task seen by two engines that agree.
        assert_eq!(
            shard(
                &[
                    ("SLURM_ARRAY_TASK_ID", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", "2"),
                    ("JOB_COMPLETION_INDEX", "1")
                ],
                None
            ),
            s(1, 2)
        );
    }

    #[test]
    fn missing_or_disagreeing_values_are_refused_by_name() {
        let err = |pairs: &[(&str, &str)], shards| shard(pairs, shards).unwrap_err();
        assert!(err(&[], None).contains("SLURM_ARRAY_TASK_ID"));
        assert!(err(&[("JOB_COMPLETION_INDEX", "1")], None).contains("--shards N"));
        assert!(
            err(
                &[
                    ("SLURM_ARRAY_TASK_ID", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", "4")
                ],
                Some(3)
            )
            .contains("--shards 3 but Slurm")
        );
        assert!(
            err(
                &[
                    ("SLURM_ARRAY_TASK_ID", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", "2"),
                    ("BATCH_TASK_INDEX", "0")
                ],
                None
            )
            .contains("disagree")
        );
        assert!(err(&[("AWS_BATCH_JOB_ARRAY_INDEX", "3")], Some(3)).contains("below the count"));
        assert!(err(&[("SLURM_ARRAY_TASK_ID", "x")], None).contains("whole number"));
        assert!(
            err(
                &[
                    ("SLURM_ARRAY_TASK_ID", "15"),
                    ("SLURM_ARRAY_TASK_MIN", "10"),
                    ("SLURM_ARRAY_TASK_STEP", "10")
                ],
                None
            )
            .contains("not on the array's grid")
        );
        assert!(
            err(
                &[
                    ("SLURM_ARRAY_TASK_ID", "3"),
                    ("SLURM_ARRAY_TASK_COUNT", "3"),
                    ("SLURM_ARRAY_TASK_MIN", "0"),
                    ("SLURM_ARRAY_TASK_MAX", "7")
                ],
                None
            )
            .contains("gaps")
        );
    }
}
