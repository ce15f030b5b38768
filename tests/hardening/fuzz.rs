//! Property harness: the config, manifest, scenario, NMPC-config and safetensors parsers on
//! random and mutated input. Each must give an error or a valid result, never a panic, and a
//! manifest it accepts names only plain files. 64 cases per parser in the default suite (a few
//! seconds); `cargo test --test cli fuzz_long -- --ignored` runs 4096.

use std::path::Path;

use candle_core::Device;
use depthgen_datasets::Manifest;
use depthgen_deploy::nmpc::scenario::Scenario;
use depthgen_deploy::nmpc::{Nmpc, NmpcConfig};
use depthgen_gen::config::GenConfig;
use depthgen_train::{Encoder, EncoderConfig};
use proptest::prelude::*;
use serde_json::Value;

/// Values that break parsers: hostile names, edge numbers, wrong types.
fn hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::String("../victim.mcap".into())),
        Just(Value::String("/etc/passwd".into())),
        Just(Value::String("a/b.mcap".into())),
        Just(Value::String("..".into())),
        Just(Value::String(String::new())),
        Just(Value::String("x\u{0}y".into())),
        Just(Value::String("seq-00000.mcap".into())),
        Just(serde_json::json!(-1)),
        Just(serde_json::json!(0)),
        Just(serde_json::json!(1)),
        Just(serde_json::json!(4_294_967_296u64)),
        Just(serde_json::json!(u64::MAX)),
        Just(serde_json::json!(1e308)),
        Just(serde_json::json!(-1e308)),
        Just(serde_json::json!(1e-320)),
        Just(serde_json::json!(0.5)),
        Just(Value::Null),
        Just(serde_json::json!([])),
        Just(serde_json::json!({})),
        Just(serde_json::json!(true)),
        any::<i64>().prop_map(|v| serde_json::json!(v)),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |v| v.is_finite())
            .prop_map(|v| serde_json::json!(v)),
    ]
}

/// One edit of a JSON document: the `pick`-th node (depth first) replaced or removed.
#[derive(Debug, Clone)]
enum Edit {
    Replace(usize, Value),
    Remove(usize),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    prop::collection::vec(
        prop_oneof![
            3 => (any::<usize>(), hostile_value()).prop_map(|(i, v)| Edit::Replace(i, v)),
            1 => any::<usize>().prop_map(Edit::Remove),
        ],
        1..4,
    )
}

fn count_nodes(v: &Value) -> usize {
    1 + match v {
        Value::Array(a) => a.iter().map(count_nodes).sum(),
        Value::Object(o) => o.values().map(count_nodes).sum(),
        _ => 0,
    }
}

/// Applies `edit` to the node numbered `*k` (decremented while walking).
fn edit_node(v: &mut Value, k: &mut usize, edit: &Edit) -> bool {
    let children: Vec<String> = match v {
        Value::Object(o) => o.keys().cloned().collect(),
        Value::Array(a) => (0..a.len()).map(|i| i.to_string()).collect(),
        _ => Vec::new(),
    };
    for key in children {
        if *k == 0 {
            match (edit, &mut *v) {
                (Edit::Replace(_, new), Value::Object(o)) => {
                    o.insert(key, new.clone());
                }
                (Edit::Replace(_, new), Value::Array(a)) => {
                    a[key.parse::<usize>().unwrap()] = new.clone();
                }
                (Edit::Remove(_), Value::Object(o)) => {
                    o.remove(&key);
                }
                (Edit::Remove(_), Value::Array(a)) => {
                    a.remove(key.parse::<usize>().unwrap());
                }
                _ => {}
            }
            return true;
        }
        *k -= 1;
        let child = match v {
            Value::Object(o) => o.get_mut(&key),
            Value::Array(a) => a.get_mut(key.parse::<usize>().unwrap()),
            _ => None,
        };
        if let Some(child) = child
            && edit_node(child, k, edit)
        {
            return true;
        }
    }
    false
}

fn mutate(base: &Value, edits: &[Edit]) -> Value {
    let mut v = base.clone();
    for e in edits {
        let n = count_nodes(&v).max(1);
        let mut k = match e {
            Edit::Replace(i, _) | Edit::Remove(i) => i % n,
        };
        edit_node(&mut v, &mut k, e);
    }
    v
}

fn base_manifest() -> Value {
    let cfg = GenConfig::default();
    let mut m = depthgen_gen::dataset::empty_manifest(&cfg, None);
    let stats = depthgen_datasets::manifest::SequenceStats::new();
    let record = depthgen_datasets::manifest::SequenceRecord {
        index: 0,
        world_seed: 1,
        family: "room".into(),
        frames: 3,
        duration_s: 0.1,
        ended_by_contact: false,
        contact_time_s: None,
        contact_geom: None,
        stats,
        config_hash: cfg.hash(),
        augmentation: None,
        import: None,
    };
    m.sequences.push(depthgen_datasets::SequenceEntry {
        file: "seq-00000.mcap".into(),
        sha256: "0".repeat(64),
        bytes: 10,
        split: depthgen_datasets::Split::Train,
        record,
    });
    m.finalize();
    serde_json::to_value(&m).unwrap()
}

fn manifest_property(dir: &Path, base: &Value, edits: &[Edit]) -> Result<(), TestCaseError> {
    let path = dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_vec(&mutate(base, edits)).unwrap()).unwrap();
    if let Ok(m) = Manifest::read(&path) {
        for s in &m.sequences {
            prop_assert!(
                depthgen_datasets::fsio::is_plain_file_name(&s.file),
                "{:?}",
                s.file
            );
        }
        prop_assert!(m.check().is_ok());
    }
    Ok(())
}

/// TOML keys of the generator config and values that stress them.
const GEN_KEYS: [(&str, &str); 21] = [
    ("", "sequences"),
    ("", "frames"),
    ("", "duration_s"),
    ("", "seed"),
    ("camera", "width"),
    ("camera", "height"),
    ("camera", "fovy_deg"),
    ("camera", "rate_hz"),
    ("world", "size_min_m"),
    ("world", "size_max_m"),
    ("world", "clutter"),
    ("flight", "min_speed_mps"),
    ("flight", "max_speed_mps"),
    ("flight", "approach_probability"),
    ("labels", "min_depth_m"),
    ("labels", "max_depth_m"),
    ("labels", "ttc0_s"),
    ("labels", "s"),
    ("quadrotor", "mass_kg"),
    ("output", "chunk_size_bytes"),
    ("output", "depth"),
];
const TOML_VALUES: [&str; 14] = [
    "0",
    "-1",
    "1",
    "3",
    "0.5",
    "1e308",
    "nan",
    "inf",
    "-inf",
    "18446744073709551615",
    "4294967296",
    "\"x\"",
    "true",
    "[1, 2]",
];

fn gen_config_property(dir: &Path, pairs: &[(usize, usize)]) -> Result<(), TestCaseError> {
    let mut tables: std::collections::BTreeMap<&str, Vec<String>> = Default::default();
    for &(k, v) in pairs {
        let (table, key) = GEN_KEYS[k % GEN_KEYS.len()];
        let line = format!("{key} = {}", TOML_VALUES[v % TOML_VALUES.len()]);
        let lines = tables.entry(table).or_default();
        if !lines.iter().any(|l| l.starts_with(&format!("{key} "))) {
            lines.push(line);
        }
    }
    let mut text = tables
        .get("")
        .map(|l| l.join("\n") + "\n")
        .unwrap_or_default();
    for (table, lines) in &tables {
        if !table.is_empty() {
            text += &format!("[{table}]\n{}\n", lines.join("\n"));
        }
    }
    let path = dir.join("gen.toml");
    std::fs::write(&path, &text).unwrap();
    if let Ok(cfg) = GenConfig::from_toml_file(&path)
        && cfg.validate().is_ok()
    {
        let _ = cfg.hash();
        prop_assert!(cfg.frames_per_sequence() >= 1, "{text}");
        let _ = depthgen_gen::sequence::SequencePlan::new(&cfg, 0);
    }
    Ok(())
}

fn scenario_property(base: &Value, edits: &[Edit]) -> Result<(), TestCaseError> {
    let text = serde_json::to_string(&mutate(base, edits)).unwrap();
    if let Ok(s) = Scenario::from_json(&text, "fuzz.json") {
        prop_assert!(s.steps >= 1 && s.plant_dt > 0.0);
        let _ = s.initial_state();
        let _ = s.obstacle_patches();
        let _ = s.reference.at(0.5);
    }
    Ok(())
}

fn nmpc_config_property(base: &Value, edits: &[Edit]) -> Result<(), TestCaseError> {
    if let Ok(cfg) = serde_json::from_value::<NmpcConfig>(mutate(base, edits))
        && Nmpc::validate(&cfg).is_ok()
    {
        let x0 = depthgen_deploy::nmpc::model::State::zeros();
        let nmpc = Nmpc::new(cfg, &x0);
        prop_assert!(
            nmpc.hover_command()
                .iter()
                .all(|u| u.is_finite() && *u > 0.0)
        );
    }
    Ok(())
}

/// A safetensors file with its JSON header edited (shapes, dtypes, offsets) or its bytes cut.
fn safetensors_property(
    dir: &Path,
    bytes: &[u8],
    header: &Value,
    edits: &[Edit],
    cut: Option<usize>,
) -> Result<(), TestCaseError> {
    let head = serde_json::to_vec(&mutate(header, edits)).unwrap();
    let data_start = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut file = (head.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(&head);
    file.extend_from_slice(&bytes[data_start..]);
    if let Some(c) = cut {
        file.truncate(c % file.len());
    }
    let path = dir.join("w.safetensors");
    std::fs::write(&path, &file).unwrap();
    let cfg = EncoderConfig {
        heads: Some(2),
        ..EncoderConfig::default()
    };
    if let Ok(encoder) = Encoder::load(&path, cfg, &Device::Cpu) {
        let x = candle_core::Tensor::zeros((1, 3, 28, 28), candle_core::DType::F32, &Device::Cpu)
            .unwrap();
        // Weights that pass the load checks give finite features.
        if let Ok(layers) = encoder.forward(&x) {
            for layer in layers {
                let values: Vec<f32> = layer.flatten_all().unwrap().to_vec1().unwrap();
                prop_assert!(values.iter().all(|v| v.is_finite()));
            }
        }
    }
    Ok(())
}

fn encoder_fixture() -> (Vec<u8>, Value) {
    let bytes = std::fs::read(crate::cli::REDUCED_ENCODER).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (bytes, header)
}

fn scenario_fixture() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/tests/fixtures/nmpc/pole.json"
    );
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Copies the files below `from` to `to`.
fn copy_tree(from: &Path, to: &Path) {
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::create_dir_all(to).unwrap();
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// `bundle verify` on a copy of a real bundle with its manifest edited (hostile values, keys
/// removed) or one byte of a listed file flipped: an edited listing never verifies, a flipped
/// byte is refused naming its file, and nothing panics. The CLI's bundle test calls it with the
/// bundle it exports.
pub(crate) fn mutated_bundles_fail_or_keep_their_listing(dir: &Path, bundle: &Path, cases: u32) {
    use depthgen_export::bundle::{VerifyOptions, verify_bundle};
    let work = dir.join("fuzz-bundle");
    copy_tree(bundle, &work);
    let manifest_path = work.join("manifest.json");
    let original = std::fs::read(&manifest_path).unwrap();
    let base: Value = serde_json::from_slice(&original).unwrap();
    let listed: Vec<String> = base["files"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(_, f)| f["bytes"].as_u64().is_some_and(|n| n > 0))
        .map(|(name, _)| name.clone())
        .collect();
    let options = || VerifyOptions { probe_cfmpc: false };
    let config = ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    };
    let cases = (
        edits(),
        any::<prop::sample::Index>(),
        any::<prop::sample::Index>(),
        1u8..=255,
    );
    let mut runner = proptest::test_runner::TestRunner::new(config);
    let outcome = runner.run(&cases, |(e, file, at, xor)| {
        let edited = mutate(&base, &e);
        std::fs::write(&manifest_path, serde_json::to_vec_pretty(&edited).unwrap()).unwrap();
        let verdict = verify_bundle(&work, options());
        std::fs::write(&manifest_path, &original).unwrap();
        if verdict.is_ok() {
            prop_assert_eq!(
                &edited["files"],
                &base["files"],
                "an edited listing verified"
            );
        }
        let name = file.get(&listed);
        let path = work.join(name);
        let mut bytes = std::fs::read(&path).unwrap();
        let i = at.index(bytes.len());
        bytes[i] ^= xor;
        std::fs::write(&path, &bytes).unwrap();
        let verdict = verify_bundle(&work, options());
        bytes[i] ^= xor;
        std::fs::write(&path, &bytes).unwrap();
        match verdict {
            Ok(_) => prop_assert!(false, "{} with byte {} flipped verified", name, i),
            Err(e) => prop_assert!(e.to_string().contains(name.as_str()), "{}", e),
        }
        Ok(())
    });
    if let Err(failure) = outcome {
        panic!("{failure}");
    }
    assert!(
        verify_bundle(&work, options()).is_ok(),
        "the copy was restored"
    );
}

macro_rules! harness {
    ($cases:expr, $($attr:meta)?) => {
        proptest! {
            #![proptest_config(ProptestConfig { cases: $cases, failure_persistence: None, ..ProptestConfig::default() })]

            $(#[$attr])?
            #[test]
            fn manifests(e in edits()) {
                let dir = tempfile::tempdir().unwrap();
                manifest_property(dir.path(), &base_manifest(), &e)?;
            }

            $(#[$attr])?
            #[test]
            fn gen_configs(pairs in prop::collection::vec((any::<usize>(), any::<usize>()), 0..8)) {
                let dir = tempfile::tempdir().unwrap();
                gen_config_property(dir.path(), &pairs)?;
            }

            $(#[$attr])?
            #[test]
            fn scenarios(e in edits()) {
                scenario_property(&scenario_fixture(), &e)?;
            }

            $(#[$attr])?
            #[test]
            fn nmpc_configs(e in edits()) {
                nmpc_config_property(&serde_json::to_value(NmpcConfig::default()).unwrap(), &e)?;
            }

            $(#[$attr])?
            #[test]
            fn encoder_checkpoints(e in edits(), cut in prop::option::weighted(0.2, any::<usize>())) {
                let dir = tempfile::tempdir().unwrap();
                let (bytes, header) = encoder_fixture();
                safetensors_property(dir.path(), &bytes, &header, &e, cut)?;
            }
        }
    };
}

mod fuzz_short {
    use super::*;
    harness!(64,);
}

mod fuzz_long {
    use super::*;
    harness!(
        4096,
        ignore = "long fuzz run: cargo test --test cli fuzz_long -- --ignored"
    );
}
