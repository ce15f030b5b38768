use std::path::{Path, PathBuf};

use depthgen_datasets::Manifest;
use depthgen_datasets::fsio::sha256_file;

use crate::GenError;

/// Shard manifests (`manifest.shard-I-of-N.json`) found in `dir`, sorted by name.
pub fn shard_manifests(dir: &Path) -> Result<Vec<PathBuf>, GenError> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| GenError::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("manifest.shard-") && n.ends_with(".json"))
        })
        .collect();
    found.sort();
    Ok(found)
}

/// Joins the shard manifests in `inputs` (folders) into `out/manifest.json`, copying sequence
/// files into `out` when they live elsewhere. The result equals a single unsharded run.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<Manifest, GenError> {
    let shards = read_shards(inputs)?;
    let (_, first) = shards
        .first()
        .ok_or_else(|| GenError::Merge("no inputs".into()))?;
    check_out_is_not_an_input(inputs, out)?;
    let mut merged = first.clone();
    let count = first.shard.map_or(0, |s| s.count);
    let mut seen = vec![false; count as usize];
    merged.sequences.clear();
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    for (dir, m) in &shards {
        let index = check_shard_belongs(dir, m, first)?;
        let Some(slot) = seen.get_mut(index as usize) else {
            return Err(GenError::Merge(format!(
                "{}: shard index {index} of {count} shards",
                dir.display()
            )));
        };
        if std::mem::replace(slot, true) {
            return Err(GenError::Merge(format!(
                "shard {index}/{count} given twice"
            )));
        }
        copy_sequences(dir, m, out, &mut merged)?;
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(GenError::Merge(format!(
            "shard {missing}/{count} is missing"
        )));
    }
    merged.shard = None;
    merged.finalize();
    merged.write(&out.join("manifest.json"))?;
    Ok(merged)
}

/// Every shard manifest of every input folder, with its folder.
fn read_shards(inputs: &[PathBuf]) -> Result<Vec<(PathBuf, Manifest)>, GenError> {
    let mut shards: Vec<(PathBuf, Manifest)> = Vec::new();
    for dir in inputs {
        let manifests = shard_manifests(dir)?;
        if manifests.is_empty() {
            return Err(GenError::Merge(format!(
                "{}: no manifest.shard-*.json",
                dir.display()
            )));
        }
        for m in manifests {
            let manifest = Manifest::read(&m)?;
            shards.push((dir.clone(), manifest));
        }
    }
    Ok(shards)
}

/// Merging in place is for shards written into one folder; copying other folders' sequences
/// into an input would change that input.
fn check_out_is_not_an_input(inputs: &[PathBuf], out: &Path) -> Result<(), GenError> {
    let folders: std::collections::BTreeSet<PathBuf> = inputs
        .iter()
        .map(|d| d.canonicalize().unwrap_or_else(|_| d.clone()))
        .collect();
    let out_is_input = out.canonicalize().is_ok_and(|o| folders.contains(&o));
    if out_is_input && folders.len() > 1 {
        return Err(GenError::Merge(format!(
            "--out {} is one of several inputs: merging would copy the others' sequences into it; choose a new folder",
            out.display()
        )));
    }
    Ok(())
}

/// A shard of the same set as `first` (shard count, sequence total, settings); its index.
fn check_shard_belongs(dir: &Path, m: &Manifest, first: &Manifest) -> Result<u32, GenError> {
    let count = first.shard.map_or(0, |s| s.count);
    let shard = m
        .shard
        .ok_or_else(|| GenError::Merge(format!("{}: a manifest without a shard", dir.display())))?;
    if shard.count != count || m.total_sequences != first.total_sequences {
        return Err(GenError::Merge(format!(
            "{}: shard {}/{} of {} sequences does not belong with shard {}/{count} of {}",
            dir.display(),
            shard.index,
            shard.count,
            m.total_sequences,
            first.shard.map_or(0, |s| s.index),
            first.total_sequences
        )));
    }
    if m.config_hash != first.config_hash {
        let differences =
            depthgen_datasets::manifest::json_differences(&first.config, &m.config, 8);
        return Err(GenError::Merge(format!(
            "{}: shard {}/{} was made with other settings than the first shard ({})",
            dir.display(),
            shard.index,
            shard.count,
            if differences.is_empty() {
                "same config, other depthgen version".to_string()
            } else {
                differences.join(", ")
            }
        )));
    }
    Ok(shard.index)
}

/// The shard's sequences, checked against their hashes, copied into `out` (temporary name, then
/// rename) unless already there, and listed in `merged`.
fn copy_sequences(
    dir: &Path,
    m: &Manifest,
    out: &Path,
    merged: &mut Manifest,
) -> Result<(), GenError> {
    for entry in &m.sequences {
        let src = dir.join(&entry.file);
        let dst = out.join(&entry.file);
        if sha256_file(&src)? != entry.sha256 {
            return Err(GenError::Merge(format!(
                "{}: checksum differs from its manifest",
                src.display()
            )));
        }
        let same = src.canonicalize().ok() == dst.canonicalize().ok();
        if !same {
            depthgen_datasets::fsio::copy_atomic(&src, &dst)?;
        }
        merged.sequences.push(entry.clone());
    }
    Ok(())
}
