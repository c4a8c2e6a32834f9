//! Fingerprints of a run's inputs, so that a rerun reuses a stage only when what it read is the
//! same: the source video or frame folder (size, modification time, and a SHA-256 of samples of
//! its content), every file an option names, and the database a stage left behind.
//!
//! Sampling keeps this cheap on hour-long videos (a few MiB read whatever the size), while an
//! edit anywhere still changes the size or the modification time; a re-encode or a different
//! video of the same length changes the sampled content.

use std::io::{Read, Seek, SeekFrom};
use std::os::unix::ffi::OsStrExt;
use std::path::Path;
use std::time::UNIX_EPOCH;

use anyhow::Context;
use sha2::{Digest, Sha256};

/// Bytes hashed at the start and at the end of a file, and at each of the points in between.
const EDGE_SAMPLE: u64 = 1 << 20;
const INNER_SAMPLE: u64 = 64 << 10;
const INNER_POINTS: u64 = 14;
/// For each file of a frame folder: bytes hashed at its start and at its end.
const FOLDER_FILE_SAMPLE: u64 = 16 << 10;

/// What a file or folder was when a stage read it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SourceFingerprint {
    /// "file" or "folder".
    pub kind: String,
    /// Size in bytes (a folder: the sum over its files).
    pub bytes: u64,
    /// Modification time in nanoseconds since 1970 (a folder: the latest over its files).
    pub modified_ns: i128,
    /// Entries of a folder (0 for a file).
    pub entries: u64,
    /// SHA-256 (hex) over the sampled content, names and sizes.
    pub sha256: String,
}

/// The identity of a file that a stage wrote (the database): changed by any write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FileIdentity {
    /// Size in bytes.
    pub bytes: u64,
    /// Modification time in nanoseconds since 1970.
    pub modified_ns: i128,
}

fn modified_ns(meta: &std::fs::Metadata) -> i128 {
    match meta.modified() {
        Ok(t) => match t.duration_since(UNIX_EPOCH) {
            Ok(d) => d.as_nanos() as i128,
            Err(e) => -(e.duration().as_nanos() as i128),
        },
        Err(_) => 0,
    }
}

impl FileIdentity {
    /// The identity of `path` now (`None` when it does not exist).
    pub fn of(path: &Path) -> Option<FileIdentity> {
        let meta = std::fs::metadata(path).ok()?;
        Some(FileIdentity {
            bytes: meta.len(),
            modified_ns: modified_ns(&meta),
        })
    }
}

/// Hashes `len` bytes of `file` from `offset` (fewer at its end).
fn hash_range(
    file: &mut std::fs::File,
    offset: u64,
    len: u64,
    h: &mut Sha256,
) -> std::io::Result<()> {
    file.seek(SeekFrom::Start(offset))?;
    let mut buf = vec![0u8; len as usize];
    let mut filled = 0;
    while filled < buf.len() {
        let n = file.read(&mut buf[filled..])?;
        if n == 0 {
            break;
        }
        filled += n;
    }
    h.update(&buf[..filled]);
    Ok(())
}

/// Hashes samples of a file of `size` bytes: its whole content when small, else both edges of
/// `edge` bytes and `inner` points of `inner_len` bytes spread between them.
fn hash_file_samples(
    path: &Path,
    size: u64,
    edge: u64,
    inner: u64,
    inner_len: u64,
    h: &mut Sha256,
) -> anyhow::Result<()> {
    let mut file =
        std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let read = |file: &mut std::fs::File, offset, len, h: &mut Sha256| {
        hash_range(file, offset, len, h).with_context(|| format!("reading {}", path.display()))
    };
    if size <= 2 * edge + inner * inner_len {
        return read(&mut file, 0, size, h);
    }
    read(&mut file, 0, edge, h)?;
    let span = size - 2 * edge - inner_len;
    for k in 1..=inner {
        read(&mut file, edge + span * k / (inner + 1), inner_len, h)?;
    }
    read(&mut file, size - edge, edge, h)
}

/// Fingerprints a video file or a frame folder (its files directly inside, by name).
pub fn fingerprint(path: &Path) -> anyhow::Result<SourceFingerprint> {
    let meta = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h = Sha256::new();
    if meta.is_dir() {
        let mut entries: Vec<_> = std::fs::read_dir(path)
            .with_context(|| format!("listing {}", path.display()))?
            .collect::<Result<_, _>>()
            .with_context(|| format!("listing {}", path.display()))?;
        entries.sort_by_key(|e| e.file_name());
        let (mut bytes, mut latest) = (0u64, i128::MIN);
        for entry in &entries {
            let name = entry.file_name();
            let p = entry.path();
            let m = std::fs::metadata(&p).with_context(|| format!("reading {}", p.display()))?;
            h.update((name.len() as u64).to_le_bytes());
            h.update(name.as_bytes());
            h.update(m.len().to_le_bytes());
            if m.is_file() {
                hash_file_samples(&p, m.len(), FOLDER_FILE_SAMPLE, 0, 0, &mut h)?;
            }
            bytes += m.len();
            latest = latest.max(modified_ns(&m));
        }
        Ok(SourceFingerprint {
            kind: "folder".into(),
            bytes,
            modified_ns: if entries.is_empty() {
                modified_ns(&meta)
            } else {
                latest
            },
            entries: entries.len() as u64,
            sha256: hex(&h.finalize()),
        })
    } else {
        h.update(meta.len().to_le_bytes());
        hash_file_samples(
            path,
            meta.len(),
            EDGE_SAMPLE,
            INNER_POINTS,
            INNER_SAMPLE,
            &mut h,
        )?;
        Ok(SourceFingerprint {
            kind: "file".into(),
            bytes: meta.len(),
            modified_ns: modified_ns(&meta),
            entries: 0,
            sha256: hex(&h.finalize()),
        })
    }
}

/// Lower-case hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_changed_byte_in_a_sampled_region_changes_the_fingerprint() {
        let dir = tempfile::tempdir().unwrap();
        let video = dir.path().join("v.bin");
        let mut data = vec![7u8; 5 << 20];
        std::fs::write(&video, &data).unwrap();
        let a = fingerprint(&video).unwrap();
        assert_eq!(a, fingerprint(&video).unwrap(), "deterministic");
        // Same size; the last MiB is always hashed.
        data[(5 << 20) - 10] = 8;
        std::fs::write(&video, &data).unwrap();
        let b = fingerprint(&video).unwrap();
        assert_ne!(a.sha256, b.sha256);
        assert_eq!(a.bytes, b.bytes);
    }

    #[test]
    fn a_folder_changes_with_a_renamed_or_edited_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.png"), b"one").unwrap();
        std::fs::write(dir.path().join("b.png"), b"two").unwrap();
        let a = fingerprint(dir.path()).unwrap();
        assert_eq!(a.entries, 2);
        std::fs::rename(dir.path().join("b.png"), dir.path().join("c.png")).unwrap();
        let b = fingerprint(dir.path()).unwrap();
        assert_ne!(a.sha256, b.sha256);
        std::fs::write(dir.path().join("c.png"), b"six").unwrap();
        assert_ne!(b.sha256, fingerprint(dir.path()).unwrap().sha256);
    }
}
