//! Signed bundles: the bundle's `manifest.json` (which lists every file with its SHA-256) signed
//! with a minisign-compatible Ed25519 key, in `manifest.json.minisig`. A Jetson holding the
//! workstation's public key can then tell a bundle that came from it from one edited together
//! with its manifest. Keys: `depthgen bundle keygen` (an unencrypted secret key, kept private by
//! file mode 0600, and its public key); `minisign -Vm manifest.json -p depthgen.pub` checks the
//! same signature.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use depthgen_datasets::fsio;
use minisign::{KeyPair, PublicKeyBox, SecretKeyBox, SignatureBox};

use crate::ExportError;

/// The signature's file name beside `manifest.json`.
pub const SIGNATURE_FILE: &str = "manifest.json.minisig";
/// The key files `keygen` writes.
pub const SECRET_KEY_FILE: &str = "depthgen.key";
pub const PUBLIC_KEY_FILE: &str = "depthgen.pub";

/// Largest key or signature file read (minisign's are a few hundred bytes).
const MAX_KEY_BYTES: u64 = 4096;

fn error(path: &Path, message: impl Into<String>) -> ExportError {
    ExportError::File {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// A key or signature file: a regular file (not a link, FIFO or folder) of at most
/// [`MAX_KEY_BYTES`]; a longer one is refused, never read in part.
fn read_small(path: &Path, what: &str) -> Result<String, ExportError> {
    use std::io::Read as _;
    let meta = path
        .symlink_metadata()
        .map_err(|e| error(path, format!("{what}: {e}")))?;
    if !meta.is_file() {
        return Err(error(
            path,
            format!("{what}: not a regular file (a link, FIFO or folder)"),
        ));
    }
    let file = std::fs::File::open(path).map_err(|e| error(path, format!("{what}: {e}")))?;
    let mut text = String::new();
    file.take(MAX_KEY_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(|e| error(path, format!("{what}: not text: {e}")))?;
    if text.len() as u64 > MAX_KEY_BYTES {
        return Err(error(
            path,
            format!("{what}: larger than {MAX_KEY_BYTES} bytes: not a minisign file"),
        ));
    }
    Ok(text)
}

/// A signature file holds minisign's four lines (untrusted comment, signature, trusted comment,
/// global signature) and nothing after them: bytes appended to a signature are refused.
fn exact_signature(text: &str, path: &Path) -> Result<(), ExportError> {
    let lines: Vec<&str> = text.trim_end_matches('\n').split('\n').collect();
    if lines.len() == 4 && !text.trim_end_matches('\n').contains('\0') {
        Ok(())
    } else {
        Err(error(
            path,
            format!(
                "not a minisign signature: {} lines (expected 4, nothing appended)",
                lines.len()
            ),
        ))
    }
}

/// Writes a new key pair into `dir` (`depthgen.key`, mode 0600, and `depthgen.pub`); refuses to
/// replace existing keys. Returns the two paths.
pub fn keygen(dir: &Path) -> Result<(PathBuf, PathBuf), ExportError> {
    let (sk_path, pk_path) = (dir.join(SECRET_KEY_FILE), dir.join(PUBLIC_KEY_FILE));
    for p in [&sk_path, &pk_path] {
        if p.exists() {
            return Err(error(
                p,
                "exists: keys are never replaced (choose another --out)",
            ));
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| error(dir, e.to_string()))?;
    let KeyPair { pk, sk } = KeyPair::generate_unencrypted_keypair()
        .map_err(|e| error(dir, format!("making a key pair: {e}")))?;
    let sk_box = sk
        .to_box(Some("depthgen bundle signing key"))
        .map_err(|e| error(&sk_path, e.to_string()))?;
    let pk_box = pk.to_box().map_err(|e| error(&pk_path, e.to_string()))?;
    write_private(&sk_path, sk_box.to_string().as_bytes())?;
    fsio::write_atomic(&pk_path, pk_box.to_string().as_bytes())
        .map_err(|e| error(&pk_path, e.to_string()))?;
    Ok((sk_path, pk_path))
}

/// `bytes` at `path`, readable by the owner only (temporary file, then rename).
fn write_private(path: &Path, bytes: &[u8]) -> Result<(), ExportError> {
    use std::io::Write as _;
    use std::os::unix::fs::OpenOptionsExt as _;
    let tmp = fsio::temp_path(path);
    // A leftover temporary (or a link planted there) goes first; create_new never follows one.
    if std::fs::symlink_metadata(&tmp).is_ok() {
        std::fs::remove_file(&tmp).map_err(|e| error(&tmp, e.to_string()))?;
    }
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(|e| error(&tmp, e.to_string()))?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| error(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| error(path, e.to_string()))
}

fn secret_key(key: &Path) -> Result<minisign::SecretKey, ExportError> {
    SecretKeyBox::from_string(&read_small(key, "--sign")?)
        .and_then(SecretKeyBox::into_unencrypted_secret_key)
        .map_err(|e| {
            error(
                key,
                format!("--sign: not an unencrypted depthgen/minisign secret key: {e}"),
            )
        })
}

/// Checks that `key` is a usable secret key, before a bundle is written with it.
pub fn check_secret_key(key: &Path) -> Result<(), ExportError> {
    secret_key(key).map(|_| ())
}

/// Signs the bundle's `manifest.json` with the secret key at `key`, into
/// `manifest.json.minisig` (the trusted comment names the manifest's SHA-256).
pub fn sign_bundle(bundle: &Path, key: &Path) -> Result<PathBuf, ExportError> {
    let sk = secret_key(key)?;
    let manifest_path = bundle.join("manifest.json");
    let manifest =
        std::fs::read(&manifest_path).map_err(|e| error(&manifest_path, e.to_string()))?;
    let comment = format!(
        "depthgen bundle manifest sha256:{}",
        fsio::sha256_hex(&manifest)
    );
    let signature = minisign::sign(None, &sk, Cursor::new(&manifest), Some(&comment), None)
        .map_err(|e| error(key, format!("signing: {e}")))?;
    let path = bundle.join(SIGNATURE_FILE);
    fsio::write_atomic(&path, signature.to_string().as_bytes())
        .map_err(|e| error(&path, e.to_string()))?;
    Ok(path)
}

/// What `bundle verify` says of a bundle's signature.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SignatureCheck {
    /// Signed by the given key.
    Valid { key_id: String },
    /// A signature is there but no key was given to check it.
    Unchecked,
    /// No signature and no key asked for one.
    Unsigned,
}

/// Checks `manifest.json.minisig` against the public key at `key` (when given): with a key, a
/// missing or bad signature is an error naming the file.
pub fn check_signature(bundle: &Path, key: Option<&Path>) -> Result<SignatureCheck, ExportError> {
    let sig_path = bundle.join(SIGNATURE_FILE);
    // Anything at the name counts as present: a link, FIFO or folder there is refused by
    // read_small, not taken for "unsigned".
    let present = sig_path.symlink_metadata().is_ok();
    let Some(key) = key else {
        return Ok(if present {
            SignatureCheck::Unchecked
        } else {
            SignatureCheck::Unsigned
        });
    };
    if !present {
        return Err(error(
            &sig_path,
            "--key given but the bundle is not signed (export it with --sign)",
        ));
    }
    let pk_text = read_small(key, "--key")?;
    let pk = PublicKeyBox::from_string(&pk_text)
        .and_then(PublicKeyBox::into_public_key)
        .map_err(|e| {
            error(
                key,
                format!("--key: not a depthgen/minisign public key: {e}"),
            )
        })?;
    let sig_text = read_small(&sig_path, "signature")?;
    exact_signature(&sig_text, &sig_path)?;
    let signature = SignatureBox::from_string(&sig_text)
        .map_err(|e| error(&sig_path, format!("not a minisign signature: {e}")))?;
    let manifest_path = bundle.join("manifest.json");
    let manifest =
        std::fs::read(&manifest_path).map_err(|e| error(&manifest_path, e.to_string()))?;
    minisign::verify(&pk, &signature, Cursor::new(&manifest), true, false, false).map_err(|e| {
        error(
            &sig_path,
            format!(
                "does not verify with {}: {e} (manifest edited, or another key)",
                key.display()
            ),
        )
    })?;
    // The public key box's second line is the key itself (base64), as `minisign -p` prints it.
    let key_id = pk_text
        .lines()
        .nth(1)
        .unwrap_or_default()
        .trim()
        .to_string();
    Ok(SignatureCheck::Valid { key_id })
}
