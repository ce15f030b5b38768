use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::DatasetError;

/// The temporary name a file is written under before it is renamed into place.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Creates the temporary file `tmp` afresh: a leftover of an interrupted run (file or link) is
/// removed first (removing a link does not follow it), then the file is created with
/// `create_new` (O_EXCL: fails on any existing path, a symlink planted since included), so a
/// write never goes through a link to a file outside the folder.
pub fn create_temp(tmp: &Path) -> std::io::Result<File> {
    match std::fs::symlink_metadata(tmp) {
        Ok(m) if m.is_dir() => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "a folder is in the way of the temporary file",
            ));
        }
        Ok(_) => std::fs::remove_file(tmp)?,
        Err(_) => {}
    }
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
}

/// Copies `src` to `dst` through a fresh temporary ([`create_temp`]), then renames it into
/// place (a link at `dst` is replaced, never followed).
pub fn copy_atomic(src: &Path, dst: &Path) -> Result<(), DatasetError> {
    let tmp = temp_path(dst);
    let result = (|| {
        let mut from = File::open(src)?;
        let mut file = create_temp(&tmp)?;
        std::io::copy(&mut from, &mut file)?;
        file.sync_all()?;
        std::fs::rename(&tmp, dst)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        DatasetError::io(dst, e)
    })
}

/// Writes `bytes` to `path` atomically: a reader sees the old file or the whole new one; the
/// temporary is created afresh ([`create_temp`]) and the rename replaces a link at `path`
/// instead of writing through it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let tmp = temp_path(path);
    let result = (|| {
        let mut file = create_temp(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        DatasetError::io(path, e)
    })
}

/// True when `name` (read from a file) is a plain file name: not empty, no path separator, not
/// `.` or `..`, no NUL. Every path a manifest names must pass, so a manifest cannot make a
/// command read or write outside its folder.
pub fn is_plain_file_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\', '\0'])
        && !Path::new(name).is_absolute()
}

/// The last component of `path` as a string (empty for none): the name a manifest records.
pub fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// SHA-256 of a file, lowercase hex. Read in 1 MiB pieces (`io::copy`'s 8 KiB buffer costs a
/// system call per 8 KiB) and hashed by ring, whose SHA-NI code is 1.6x the `sha2` crate's on
/// multi-GB sources (1.7 s against 2.8 s for a 1.9 GB file on an AVX2 EPYC).
pub fn sha256_file(path: &Path) -> Result<String, DatasetError> {
    use std::io::Read as _;
    let mut file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mut hasher = ring::digest::Context::new(&ring::digest::SHA256);
    let mut buf = vec![0u8; 1 << 20];
    loop {
        match file.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => hasher.update(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(DatasetError::io(path, e)),
        }
    }
    Ok(hex(hasher.finish().as_ref()))
}

/// SHA-256 of `bytes`, lowercase hex (ring, as [`sha256_file`]).
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(ring::digest::digest(&ring::digest::SHA256, bytes).as_ref())
}

/// Lowercase hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes
        .iter()
        .fold(String::with_capacity(bytes.len() * 2), |mut s, b| {
            let _ = write!(s, "{b:02x}");
            s
        })
}

/// An exclusive lock on a folder (`.depthgen.lock` in it), held while a job writes there: a second
/// job on the same folder fails at once instead of corrupting the first one's temporaries.
/// The OS releases the lock when the process ends, so a killed run leaves no stale lock.
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
}

/// Name of the lock file [`FolderLock`] holds.
pub const LOCK_FILE: &str = ".depthgen.lock";

impl FolderLock {
    /// Takes the lock on `dir` (which must exist), or fails naming the folder.
    pub fn acquire(dir: &Path) -> Result<Self, DatasetError> {
        let path = dir.join(LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| DatasetError::io(&path, e))?;
        match file.try_lock() {
            Ok(()) => Ok(Self { _file: file }),
            Err(std::fs::TryLockError::WouldBlock) => Err(DatasetError::invalid(
                dir,
                "another depthgen job is writing into this folder (wait for it, or choose another --out)",
            )),
            // A filesystem without file locks (some network mounts) must not stop a job: it
            // runs unlocked there, as before locks existed.
            Err(std::fs::TryLockError::Error(e)) if e.kind() == std::io::ErrorKind::Unsupported => {
                Ok(Self { _file: file })
            }
            Err(std::fs::TryLockError::Error(e)) => Err(DatasetError::io(&path, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_hashes_match_the_digest_of_the_bytes() {
        use sha2::{Digest, Sha256};
        let dir = tempfile::tempdir().unwrap();
        let abc = dir.path().join("abc");
        std::fs::write(&abc, b"abc").unwrap();
        // FIPS 180-2, appendix B.1.
        assert_eq!(
            sha256_file(&abc).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        // Several read pieces and a short last one.
        let bytes: Vec<u8> = (0..(3 << 20) + 12_345)
            .map(|k| (k * 31 % 253) as u8)
            .collect();
        let big = dir.path().join("big");
        std::fs::write(&big, &bytes).unwrap();
        assert_eq!(sha256_file(&big).unwrap(), hex(&Sha256::digest(&bytes)));
        assert_eq!(sha256_hex(&bytes), hex(&Sha256::digest(&bytes)));
        assert_eq!(sha256_hex(b"abc"), sha256_file(&abc).unwrap());
        assert!(sha256_file(&dir.path().join("missing")).is_err());
    }
}
