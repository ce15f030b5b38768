//! Errors point the right way: the key at fault, the settings that differ, each cause once.

use super::{assert_refused, dataset};
use crate::cli::{run, tiny};

#[test]
fn a_partial_table_takes_defaults_and_a_bad_value_blames_its_own_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(&cfg, "[quadrotor]\narm_m = 0.2\n").unwrap();
    let out = dir.path().join("d");
    let mut args = tiny(out.to_str().unwrap(), &["--config", cfg.to_str().unwrap()]);
    args.extend(["--frames", "3", "--sequences", "1"]);
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(&cfg, "[labels]\nmax_depth_m = nan\n").unwrap();
    let o = run(&args);
    assert_refused(&o, &["labels.max_depth_m"]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("min_depth_m"));
}

#[test]
fn os_errors_are_printed_once() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let o = run(&tiny(file.to_str().unwrap(), &["--frames", "3"]));
    assert_refused(&o, &["a-file"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(stderr.matches("(os error").count(), 1, "{stderr}");
}

#[test]
fn merge_names_the_settings_two_shards_differ_in() {
    let dir = tempfile::tempdir().unwrap();
    let s0 = dir.path().join("s0");
    let s1 = dir.path().join("s1");
    for (s, shard, seed) in [(&s0, "0/2", "1"), (&s1, "1/2", "2")] {
        let o = run(&tiny(
            s.to_str().unwrap(),
            &[
                "--sequences",
                "2",
                "--frames",
                "3",
                "--shard",
                shard,
                "--seed",
                seed,
            ],
        ));
        assert!(o.status.success());
    }
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        "--out",
        dir.path().join("all").to_str().unwrap(),
    ]);
    assert_refused(&o, &["seed: 1 -> 2"]);
}

#[test]
fn nmpc_step_errors_say_which_step_and_what_to_change() {
    use depthgen_deploy::nmpc::NmpcError;
    use depthgen_deploy::nmpc::qp::QpError;
    let e = NmpcError::AtStep {
        step: 17,
        t_s: 0.17,
        error: Box::new(NmpcError::Qp(QpError::Infeasible)),
    };
    let text = e.to_string();
    assert!(text.contains("control step 17 (t = 0.170 s)"), "{text}");
    assert!(text.contains("rotor_krpm_max"), "{text}");
    assert_eq!(text.matches("infeasible").count(), 1, "{text}");
    // And from a real closed loop: one QP iteration cannot steer round the pole.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.json");
    std::fs::write(&cfg, r#"{"qp_max_iterations": 1}"#).unwrap();
    let o = run(&[
        "nmpc",
        "sim",
        "--scenario",
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/deploy/tests/fixtures/nmpc/pole.json"
        ),
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("o.csv").to_str().unwrap(),
    ]);
    assert_refused(
        &o,
        &["scenario pole: control step", "raise qp_max_iterations"],
    );
}

#[test]
fn a_dataset_that_is_fine_reads_back() {
    // The checks above must not refuse good data: every reader on a fresh dataset succeeds.
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 2, 4);
    let d = data.to_str().unwrap();
    for args in [
        vec!["stats", d],
        vec![
            "inspect",
            d,
            "--out",
            dir.path().join("p").to_str().unwrap(),
        ],
        vec![
            "augment",
            d,
            "--out",
            dir.path().join("a").to_str().unwrap(),
            "--ops",
            "gray",
            "--quiet",
        ],
    ] {
        let o = run(&args);
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

/// A full disk (a 1 MiB tmpfs mounted in a user namespace) stops `gen` with the OS's words and
/// the file it was writing, and leaves no temporary file behind. A machine without
/// unprivileged user namespaces says so and skips.
#[test]
fn a_full_disk_names_the_file_and_leaves_no_temporary_file() {
    use std::process::Command;
    let namespaces = Command::new("unshare").args(["-rm", "true"]).output();
    if !namespaces.is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: no unprivileged user namespaces here (unshare -rm)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let small = dir.path().join("small");
    std::fs::create_dir(&small).unwrap();
    let out = small.join("out");
    let script = format!(
        "mount -t tmpfs -o size=1m none '{small}' || exit 97\n\
         '{bin}' gen --out '{out}' --height 64 --width 96 --quiet --sequences 2 --frames 150\n\
         echo \"exit=$?\"\nls -A '{out}'\n",
        small = small.display(),
        bin = env!("CARGO_BIN_EXE_depthgen"),
        out = out.display(),
    );
    let o = Command::new("unshare")
        .args(["-rm", "sh", "-c", &script])
        .output()
        .unwrap();
    if o.status.code() == Some(97) {
        eprintln!("skipped: no tmpfs mount in a user namespace here");
        return;
    }
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(stdout.contains("exit=1"), "{stdout}\n{stderr}");
    assert!(stderr.contains("No space left on device"), "{stderr}");
    assert!(stderr.contains(&out.display().to_string()), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let left: Vec<&str> = stdout.lines().filter(|l| l.ends_with(".tmp")).collect();
    assert!(left.is_empty(), "temporary files left: {left:?}\n{stdout}");
}
