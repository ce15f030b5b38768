//! Numbers are checked where they enter, in the type they are used in: non-finite values,
//! values that vanish in f32, counts of zero, unknown indices, a grid that would merge runs.

use super::{assert_refused, dataset};
use crate::cli::{run, tiny, write_png};

#[test]
fn non_finite_config_values_are_refused_naming_their_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    let out = dir.path().join("d");
    for (toml, key) in [
        ("[labels]\nttc0_s = nan\n", "labels.ttc0_s"),
        ("[labels]\nmax_depth_m = nan\n", "labels.max_depth_m"),
        ("[labels]\nk = inf\n", "labels.k"),
        ("[flight]\nmin_speed_mps = nan\n", "flight.min_speed_mps"),
    ] {
        std::fs::write(&cfg, toml).unwrap();
        let mut args = tiny(out.to_str().unwrap(), &["--config", cfg.to_str().unwrap()]);
        args.extend(["--frames", "3"]);
        assert_refused(&run(&args), &[key]);
        assert!(!out.join("seq-00000.mcap").exists());
    }
}

#[test]
fn flags_are_checked_in_the_type_they_are_used_in() {
    let dir = tempfile::tempdir().unwrap();
    let img = dir.path().join("in.png");
    write_png(&img, 8, 8, &[128; 8 * 8 * 3]);
    let out = dir.path().join("o.png");
    let apply = |extra: &[&str]| {
        let mut args = vec![
            "augment",
            "apply",
            img.to_str().unwrap(),
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    // 1e-46 is a positive f64 and 0 as the f32 the kernel is computed in.
    assert_refused(
        &apply(&["--op", "gaussian-blur", "--kernel", "3", "--sigma", "1e-46"]),
        &["sigma"],
    );
    assert_refused(
        &apply(&["--op", "brightness", "--factor", "1e39"]),
        &["brightness factor"],
    );
    assert_refused(
        &apply(&["--op", "contrast", "--factor", "nan"]),
        &["contrast factor"],
    );
    assert!(!out.exists());
    assert!(
        apply(&["--op", "gaussian-blur", "--kernel", "3", "--sigma", "0.5"])
            .status
            .success()
    );
    let o = run(&tiny(
        dir.path().join("d").to_str().unwrap(),
        &["--frames", "0"],
    ));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--frames"));
}

#[test]
fn counts_of_zero_unknown_sequences_and_merged_grids_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), "d", 2, 6);
    let d = data.to_str().unwrap();
    let runs = dir.path().join("runs");
    let r = runs.to_str().unwrap();
    let train = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "--data",
            d,
            "--out",
            r,
            "--encoder",
            "scratch",
            "--scratch-features",
            "2x3",
            "--history",
            "1",
            "--quiet",
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    assert_refused(&train(&["--epochs", "0"]), &["--epochs"]);
    assert_refused(
        &train(&["--max-train-samples", "0"]),
        &["--max-train-samples"],
    );
    assert_refused(&train(&["--lr", "nan"]), &["--lr"]);
    assert!(!runs.join("checkpoint.safetensors").exists());
    assert_refused(
        &run(&[
            "inspect",
            d,
            "--seq",
            "9",
            "--out",
            dir.path().join("p").to_str().unwrap(),
        ]),
        &["--seq 9", "no such sequence"],
    );
    let ablate = |vary: &[&str]| {
        let mut args = vec!["ablate", "--data", d, "--out", r, "--encoder", "scratch"];
        for v in vary {
            args.extend(["--vary", v]);
        }
        run(&args)
    };
    assert_refused(
        &ablate(&["history=1", "history=2"]),
        &["--vary history", "given twice"],
    );
    assert_refused(&ablate(&["history=1,1"]), &["listed twice"]);
    // A run resumed with another setting names it; its own settings resume it.
    let o = train(&["--epochs", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_refused(
        &train(&["--epochs", "1", "--resume", "--lr", "0.001"]),
        &["config.lr: 0.0003 -> 0.001"],
    );
    assert_refused(
        &train(&["--epochs", "2", "--resume"]),
        &["config.epochs: 1 -> 2"],
    );
    let o = train(&["--epochs", "1", "--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// fly: values that wrap, saturate, overflow or have no effect are refused before any flight,
/// naming the flag or key.
#[test]
fn fly_refuses_values_that_wrap_saturate_or_do_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("f");
    let o = out.to_str().unwrap();
    for (extra, want) in [
        (
            &["--seed", "18446744073708551616", "--sweep", "qc=1"][..],
            "--seed 18446744073708551616: expected at most",
        ),
        (&["--clearance-merge", "1e-19"][..], "clearance_merge_m"),
        (&["--sweep", "qc=1e300"][..], "collision.weight = 1e300"),
        (&["--qc", "1e300"][..], "collision.weight = 1e300"),
        (
            &["--grid-quantile", "0.2"][..],
            "--grid-quantile reads a model's bin distribution",
        ),
        (
            &["--sweep", "quantile=0.2"][..],
            "--sweep quantile= reads a model's",
        ),
        (
            &["--px4-release", "1.15"][..],
            "--px4-release has no effect without --controller px4",
        ),
        (
            &["--px4-command", "motors"][..],
            "--px4-command has no effect",
        ),
        (
            &["--curve", "spacing=2,2"][..],
            "--curve spacing: 2 is listed twice",
        ),
    ] {
        let mut args = vec!["fly", "--out", o, "--worlds", "1", "--quiet"];
        args.extend_from_slice(extra);
        assert_refused(&run(&args), &[want]);
        assert!(!out.join("flights.json").exists(), "{extra:?} flew");
    }
}
