//! Writing files so that a crash never leaves half of one, and nothing is replaced by
//! accident. The one copy of these helpers: the run directory ([`crate::run::dir`]), the data
//! fetcher, the response cache and the binary's outputs all write through them.
//!
//! - [`write_atomic`]: the whole file or nothing: a temporary file beside it (a name no other
//!   writer uses), written, fsynced, renamed over the target, and the directory fsynced, so
//!   the rename survives a power cut too.
//! - [`write_new`]: the same, but refusing a target that exists (`link(2)` of the temporary
//!   file: atomic, and it never replaces a file that appeared meanwhile).
//! - [`append_synced`]: one line appended and fsynced (a record survives a SIGKILL once the
//!   call returns).
//! - [`sha256_of`]: a file's length and SHA-256, read in pieces (the data check's sums and a
//!   local engine's identity; model files are gigabytes).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static SEQ: AtomicU64 = AtomicU64::new(0);

/// A temporary name beside `path` that no other writer (thread or process) uses.
fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    path.with_file_name(format!(
        ".{name}.{}.{}.tmp",
        std::process::id(),
        SEQ.fetch_add(1, Ordering::Relaxed)
    ))
}

fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// Fsync a directory, so that a rename or a new entry in it is durable. Best effort: some
/// file systems refuse to open a directory for syncing.
pub fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

fn write_temp(path: &Path, bytes: &[u8]) -> std::io::Result<PathBuf> {
    let tmp = temp_path(path);
    let result = (|| {
        let mut f = std::fs::OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    match result {
        Ok(()) => Ok(tmp),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Write `bytes` to `path` atomically and durably (see the module docs). Replaces `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = write_temp(path, bytes)?;
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    sync_dir(parent_of(path));
    Ok(())
}

/// Write `bytes` to `path` atomically, refusing (`AlreadyExists`) when `path` exists.
pub fn write_new(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = write_temp(path, bytes)?;
    let linked = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    linked?;
    sync_dir(parent_of(path));
    Ok(())
}

/// Append `line` and a newline to `file`, then fsync its data.
pub fn append_synced(file: &mut std::fs::File, line: &str) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(line.len() + 1);
    buf.extend_from_slice(line.as_bytes());
    buf.push(b'\n');
    file.write_all(&buf)?;
    file.sync_data()
}

/// A file's length in bytes and its SHA-256 (lower-case hex), read in 1 MiB pieces so that a
/// model file of gigabytes is never held in memory.
pub fn sha256_of(path: &Path) -> std::io::Result<(u64, String)> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        len += n as u64;
    }
    Ok((len, hex::encode(h.finalize())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_writes_replace_and_new_writes_refuse() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let e = write_new(&p, b"three").unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::AlreadyExists);
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        write_new(&dir.path().join("b.json"), b"b").unwrap();
        // No temporary file is left behind.
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn sha256_of_reads_past_one_piece_and_names_a_missing_file() {
        use sha2::{Digest, Sha256};
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.gguf");
        // Longer than the 1 MiB piece, and not a multiple of it.
        let bytes: Vec<u8> = (0..(5u32 << 19) + 7).map(|i| (i % 251) as u8).collect();
        std::fs::write(&p, &bytes).unwrap();
        let (len, sum) = sha256_of(&p).unwrap();
        assert_eq!(len, bytes.len() as u64);
        assert_eq!(sum, hex::encode(Sha256::digest(&bytes)));
        let e = sha256_of(&dir.path().join("absent.gguf")).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::NotFound);
    }
}
