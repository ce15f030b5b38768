//! Where encoder weights come from: a file path, or a Hugging Face model id looked up in the local
//! Hugging Face cache (`$HF_HUB_CACHE`, `$HF_HOME/hub`, `~/.cache/huggingface/hub`) and
//! downloaded into it through hf-hub where a network exists.

use std::path::{Path, PathBuf};

/// Known Depth-Anything-S repositories and the checkpoint file each holds.
pub const KNOWN_MODELS: [(&str, &str); 4] = [
    (
        "depth-anything/Depth-Anything-V2-Small",
        "depth_anything_v2_vits.pth",
    ),
    (
        "depth-anything/Depth-Anything-V2-Small-hf",
        "model.safetensors",
    ),
    ("LiheYoung/depth_anything_vits14", "pytorch_model.bin"),
    ("LiheYoung/depth-anything-small-hf", "model.safetensors"),
];

/// Errors resolving a weights argument.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error(
        "{arg}: no such file, and not a Hugging Face model id (ORG/NAME[:FILE]); known ids: {known}"
    )]
    NotFound { arg: String, known: String },
    #[error(
        "{id}: {file} is not in the Hugging Face cache ({cache}) and could not be downloaded ({reason}). \
         On a machine with a network run `huggingface-cli download {id} {file}` and copy the cache folder \
         here, or download https://huggingface.co/{id}/resolve/main/{file} and pass --encoder-weights PATH"
    )]
    Offline {
        id: String,
        file: String,
        cache: String,
        reason: String,
    },
}

/// The Hugging Face hub cache folder, as huggingface_hub resolves it.
pub fn hf_cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("HF_HUB_CACHE") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("HF_HOME") {
        return PathBuf::from(p).join("hub");
    }
    let home = std::env::var_os("HOME").map_or_else(|| PathBuf::from("."), PathBuf::from);
    home.join(".cache").join("huggingface").join("hub")
}

/// Splits `ORG/NAME[:FILE]` into id and file (the known file of the id when none is given).
pub fn parse_model_id(arg: &str) -> Option<(String, String)> {
    let (id, file) = match arg.split_once(':') {
        Some((id, file)) => (id, Some(file.to_string())),
        None => (arg, None),
    };
    let mut parts = id.split('/');
    let (org, name) = (parts.next()?, parts.next()?);
    if parts.next().is_some() || org.is_empty() || name.is_empty() || id.contains('\\') {
        return None;
    }
    let file = file.or_else(|| {
        KNOWN_MODELS
            .iter()
            .find(|(k, _)| *k == id)
            .map(|(_, f)| (*f).to_string())
    })?;
    Some((id.to_string(), file))
}

/// A file path as it is; else a model id from the cache, downloading it where a network exists.
pub fn resolve(arg: &Path) -> Result<PathBuf, WeightsError> {
    if arg.exists() {
        return Ok(arg.to_path_buf());
    }
    let text = arg.to_string_lossy();
    let Some((id, file)) = parse_model_id(&text) else {
        return Err(WeightsError::NotFound {
            arg: text.into_owned(),
            known: KNOWN_MODELS
                .iter()
                .map(|(k, _)| *k)
                .collect::<Vec<_>>()
                .join(", "),
        });
    };
    let cache_dir = hf_cache_dir();
    let cache = hf_hub::Cache::new(cache_dir.clone());
    if let Some(path) = cache.model(id.clone()).get(&file) {
        return Ok(path);
    }
    let reason = if std::env::var_os("HF_HUB_OFFLINE").is_some_and(|v| v != "0") {
        "HF_HUB_OFFLINE is set".to_string()
    } else {
        match hf_hub::api::sync::ApiBuilder::from_cache(cache).build() {
            Ok(api) => match api.model(id.clone()).get(&file) {
                Ok(path) => return Ok(path),
                Err(e) => e.to_string(),
            },
            Err(e) => e.to_string(),
        }
    };
    Err(WeightsError::Offline {
        id,
        file,
        cache: cache_dir.display().to_string(),
        reason,
    })
}
