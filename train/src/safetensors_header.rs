//! The safetensors header, written by hand for the feature cache (streamed: the header goes out
//! before the data exists) and the run files (sorted metadata: `safetensors::serialize` writes
//! its metadata `HashMap` in random order, so equal weights would not give equal bytes).

/// One tensor of the file, in data order.
#[derive(Debug, Clone)]
pub struct Entry<'a> {
    pub name: &'a str,
    /// safetensors dtype name: `F32`, `F16`, `I64`.
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    /// Bytes of data.
    pub bytes: usize,
}

/// The file's first bytes: header length (u64 LE), then the JSON header (keys sorted) padded
/// with spaces so the data starts 8-byte aligned, as the reference writer does. The data of the
/// entries follows back to back in the order given.
pub fn encode(entries: &[Entry<'_>], metadata: serde_json::Value) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), metadata);
    let mut offset = 0usize;
    for e in entries {
        let end = offset + e.bytes;
        header.insert(
            e.name.to_string(),
            serde_json::json!({ "dtype": e.dtype, "shape": e.shape, "data_offsets": [offset, end] }),
        );
        offset = end;
    }
    let mut json =
        serde_json::to_vec(&serde_json::Value::Object(header)).expect("header serialises");
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + json.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out
}
