//! `depthgen slurm` on a real one-node Slurm cluster (Debian's slurmctld, slurmd and munge,
//! started for the test by `scripts/slurm_cluster.sh` in a temporary folder, stopped after):
//! arrays and merges equal one run byte for byte, a failed task is named and stops the merge,
//! a task cancelled while it writes leaves nothing half written and a resubmission finishes it.
//! Where no cluster can start (no root, no packages) the test says why and passes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use crate::cli::{TINY_FLY, assert_same_files, depthgen, walk};

/// A running one-node cluster; stopped (by pid) when dropped.
struct Cluster {
    dir: tempfile::TempDir,
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm_cluster.sh")
}

impl Cluster {
    fn start() -> Option<Self> {
        let check = Command::new("bash")
            .arg(script())
            .arg("check")
            .output()
            .unwrap();
        if !check.status.success() {
            eprintln!(
                "SKIPPED: no Slurm cluster here: {}",
                String::from_utf8_lossy(&check.stdout).trim()
            );
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let o = Command::new("bash")
            .arg(script())
            .arg("start")
            .arg(dir.path())
            .arg("2")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "the cluster did not start: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        Some(Self { dir })
    }

    fn conf(&self) -> PathBuf {
        self.dir.path().join("slurm.conf")
    }

    /// `depthgen ARGS` with this cluster's SLURM_CONF.
    fn depthgen(&self, args: &[&str]) -> Output {
        depthgen()
            .args(args)
            .env("SLURM_CONF", self.conf())
            .output()
            .unwrap()
    }

    fn cli(&self, program: &str, args: &[&str]) -> String {
        let o = Command::new(program)
            .args(args)
            .env("SLURM_CONF", self.conf())
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).into_owned()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(script())
            .arg("stop")
            .arg(self.dir.path())
            .output();
    }
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn gen_args(out: &str, frames: &str) -> Vec<String> {
    [
        "gen",
        "--out",
        out,
        "--height",
        "64",
        "--width",
        "96",
        "--quiet",
        "--sequences",
        "6",
        "--frames",
        frames,
    ]
    .map(String::from)
    .to_vec()
}

fn slurm_args<'a>(tasks: &'a str, extra: &[&'a str], job: &'a [String]) -> Vec<&'a str> {
    let mut a = vec!["slurm", "--tasks", tasks];
    a.extend_from_slice(extra);
    a.extend(job.iter().map(String::as_str));
    a
}

#[test]
fn gen_and_fly_arrays_on_a_real_slurm_cluster_equal_one_run() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();

    // gen as a 4-task array (2 at a time) and its merge: one run's bytes.
    ok(&depthgen().args(gen_args(&p("one"), "5")).output().unwrap());
    let job = gen_args(&p("all"), "5");
    ok(&cluster.depthgen(&slurm_args("4", &["--max-running", "2", "--wait"], &job)));
    assert_same_files(&dir.path().join("one"), &dir.path().join("all"));
    for t in 0..4 {
        assert!(
            dir.path()
                .join(format!("all.slurm/logs/task-{t}.out"))
                .exists()
        );
    }
    // Again: nothing left to submit.
    let again = ok(&cluster.depthgen(&slurm_args("4", &["--wait"], &job)));
    assert!(
        again.contains("\"array_job\":null") && again.contains("\"merge_job\":null"),
        "{again}"
    );

    // fly as a 3-task array: summary, flights, charts equal one run's.
    std::fs::write(p("fly.json"), TINY_FLY).unwrap();
    let fly = |out: &str| -> Vec<String> {
        [
            "fly",
            "--out",
            out,
            "--worlds",
            "3",
            "--config",
            &p("fly.json"),
            "--compare",
            "oracle,none",
            "--no-mcap",
            "--quiet",
        ]
        .map(String::from)
        .to_vec()
    };
    ok(&depthgen().args(fly(&p("fly-one"))).output().unwrap());
    let job = fly(&p("fly-all"));
    ok(&cluster.depthgen(&slurm_args("3", &["--wait"], &job)));
    assert_same_files(&dir.path().join("fly-one"), &dir.path().join("fly-all"));
    // A curve as a 2-task array: every point and the curve files of one run.
    let curve = |out: &str| -> Vec<String> {
        let mut a = fly(out);
        a.extend(["--curve".to_string(), "speed=2,3".to_string()]);
        a
    };
    ok(&depthgen().args(curve(&p("curve-one"))).output().unwrap());
    let job = curve(&p("curve-all"));
    ok(&cluster.depthgen(&slurm_args("2", &["--wait"], &job)));
    assert_same_files(&dir.path().join("curve-one"), &dir.path().join("curve-all"));
    // Recorded flights (tuning worlds) as a 2-task array: the recording of one run too.
    let recorded = |out: &str, rec: &str| -> Vec<String> {
        let mut a = fly(out);
        a.extend(["--record", rec, "--seed", "1000000"].map(String::from));
        a
    };
    ok(&depthgen()
        .args(recorded(&p("rec-fly-one"), &p("rec-one")))
        .output()
        .unwrap());
    let job = recorded(&p("rec-fly-all"), &p("rec-all"));
    ok(&cluster.depthgen(&slurm_args("2", &["--wait"], &job)));
    assert_same_files(
        &dir.path().join("rec-fly-one"),
        &dir.path().join("rec-fly-all"),
    );
    assert_same_files(&dir.path().join("rec-one"), &dir.path().join("rec-all"));

    // A task that fails (its shard folder is a file): the merge fails naming it and its log;
    // the same command afterwards runs only that task and gives one run's bytes.
    std::fs::create_dir_all(p("failing.slurm")).unwrap();
    std::fs::write(p("failing.slurm/shard-2"), "in the way").unwrap();
    let job = gen_args(&p("failing"), "5");
    let o = cluster.depthgen(&slurm_args("4", &["--wait"], &job));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let log = format!("{}/logs/task-2.out", p("failing.slurm"));
    assert!(
        err.contains("task 2 of 4 did not finish") && err.contains(&log),
        "{err}"
    );
    assert!(!dir.path().join("failing/manifest.json").exists());
    std::fs::remove_file(p("failing.slurm/shard-2")).unwrap();
    let resubmitted = ok(&cluster.depthgen(&slurm_args("4", &["--wait"], &job)));
    assert!(resubmitted.contains("\"tasks\":[2]"), "{resubmitted}");
    assert_same_files(&dir.path().join("one"), &dir.path().join("failing"));

    scancel_mid_write_then_resubmit(&cluster, dir.path());
    recipe_as_a_chain_of_jobs(&cluster, dir.path());
}

/// The tiny recipe through Slurm (a job per step, chained afterok; its flying steps as arrays and
/// merges) ends with the weights and bundle of the same recipe run locally; a step that fails cancels the rest, is named with its
/// log, and the same command afterwards resubmits from it.
fn recipe_as_a_chain_of_jobs(cluster: &Cluster, dir: &Path) {
    let file = dir.join("tiny.toml");
    std::fs::write(&file, crate::cli::TINY_RECIPE).unwrap();
    let recipe = [
        "recipe",
        file.to_str().unwrap(),
        "--out",
        "out",
        "--threads",
        "2",
        "--quiet",
    ];
    // Each in its own folder with the same relative --out: runs record their paths.
    let (local, on_slurm) = (dir.join("recipe-local"), dir.join("recipe-slurm"));
    for d in [&local, &on_slurm] {
        std::fs::create_dir_all(d).unwrap();
    }
    ok(&depthgen()
        .current_dir(&local)
        .args(recipe)
        .output()
        .unwrap());
    // The first step run here already (the chain submits the rest), then the rounds cannot be
    // written (a file where their folder goes): the first flying step fails.
    let mut first = recipe.to_vec();
    first.extend(["--step", "gen"]);
    ok(&depthgen()
        .current_dir(&on_slurm)
        .args(&first)
        .output()
        .unwrap());
    std::fs::write(on_slurm.join("out/rounds"), "in the way").unwrap();
    // The flying steps (tuning, the recorded round) as 2-task arrays.
    let mut slurm = vec!["slurm", "--wait", "--tasks", "2"];
    slurm.extend(recipe);
    let run_slurm = || {
        depthgen()
            .current_dir(&on_slurm)
            .args(&slurm)
            .env("SLURM_CONF", cluster.conf())
            .output()
            .unwrap()
    };
    let o = run_slurm();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("\"skipped\":[\"gen\"]"));
    assert!(
        err.contains("step tuning-0 did not finish") && err.contains("out.slurm/logs/tuning-0.out"),
        "{err}"
    );
    assert!(!on_slurm.join("out/run").exists());
    std::fs::remove_file(on_slurm.join("out/rounds")).unwrap();
    let resubmitted = ok(&run_slurm());
    assert!(
        resubmitted.contains("\"skipped\":[\"gen\",\"train-r0\"]"),
        "{resubmitted}"
    );
    for f in [
        "run/weights.safetensors",
        "bundle/manifest.json",
        "bundle/decoder.onnx",
    ] {
        assert!(
            std::fs::read(local.join("out").join(f)).unwrap()
                == std::fs::read(on_slurm.join("out").join(f)).unwrap(),
            "{f} differs between the local and the Slurm recipe"
        );
    }
}

/// A task cancelled while it writes (`scancel`): the merge names it, the shard holds only
/// complete sequences, and the resubmission finishes with one run's bytes.
fn scancel_mid_write_then_resubmit(cluster: &Cluster, dir: &Path) {
    let p = |name: &str| dir.join(name).to_str().unwrap().to_string();
    let frames = "2500";
    ok(&depthgen()
        .args(gen_args(&p("long-one"), frames))
        .output()
        .unwrap());
    let job = gen_args(&p("long"), frames);
    let submitted = ok(&cluster.depthgen(&slurm_args("2", &[], &job)));
    let v: serde_json::Value = serde_json::from_str(submitted.trim()).unwrap();
    let array = v["array_job"].as_str().unwrap().to_string();
    let task = format!("{array}_1");
    let started = Instant::now();
    while !cluster
        .cli("squeue", &["-h", "-t", "R", "-o", "%i", "-j", &task])
        .contains(&task)
    {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "task 1 never ran"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // Let it write its first sequence, then cancel it mid-way.
    std::thread::sleep(Duration::from_millis(1500));
    cluster.cli("scancel", &[&task]);
    let merge = v["merge_job"].as_str().unwrap();
    let started = Instant::now();
    while !cluster
        .cli(
            "squeue",
            &["-h", "-o", "%i", "-j", &format!("{array},{merge}")],
        )
        .trim()
        .is_empty()
    {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "the jobs never ended"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let merge_log = std::fs::read_to_string(dir.join("long.slurm/logs/merge.out")).unwrap();
    assert!(
        merge_log.contains("task 1 of 2 did not finish"),
        "{merge_log}"
    );
    // Nothing half written: every sequence file in the cancelled shard reads back whole.
    let shard = dir.join("long.slurm/shard-1");
    for f in walk(&shard) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("seq-") && name.ends_with(".mcap") {
            let mut r = depthgen_datasets::SequenceReader::open(&f).unwrap();
            assert!(!r.is_empty());
            r.frame(r.len() - 1).unwrap();
        }
    }
    ok(&cluster.depthgen(&slurm_args("2", &["--wait"], &job)));
    assert_same_files(&dir.join("long-one"), &dir.join("long"));
}
