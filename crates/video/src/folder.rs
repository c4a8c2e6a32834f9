//! Image folders as frame sources: PNG and JPEG files in natural order.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use crate::error::{Result, VideoError};

/// Compares file names the way people number frames: digit runs by value ("img2" < "img10"),
/// other text case-insensitively, ties broken by the plain byte order so the order is total.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (ca, cb) = (chunks(a), chunks(b));
    for (x, y) in ca.iter().zip(cb.iter()) {
        let o = match (x, y) {
            (Chunk::Num(p), Chunk::Num(q)) => {
                let (p, q) = (p.trim_start_matches('0'), q.trim_start_matches('0'));
                p.len().cmp(&q.len()).then_with(|| p.cmp(q))
            }
            (Chunk::Num(_), Chunk::Text(_)) => Ordering::Less,
            (Chunk::Text(_), Chunk::Num(_)) => Ordering::Greater,
            (Chunk::Text(p), Chunk::Text(q)) => p.to_lowercase().cmp(&q.to_lowercase()),
        };
        if o != Ordering::Equal {
            return o;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

enum Chunk<'a> {
    Num(&'a str),
    Text(&'a str),
}

fn chunks(s: &str) -> Vec<Chunk<'_>> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut digit: Option<bool> = None;
    for (i, c) in s.char_indices() {
        let d = c.is_ascii_digit();
        if let Some(prev) = digit {
            if prev != d {
                let part = &s[start..i];
                out.push(if prev {
                    Chunk::Num(part)
                } else {
                    Chunk::Text(part)
                });
                start = i;
            }
        }
        digit = Some(d);
    }
    if let Some(prev) = digit {
        let part = &s[start..];
        out.push(if prev {
            Chunk::Num(part)
        } else {
            Chunk::Text(part)
        });
    }
    out
}

/// The PNG/JPEG files directly inside `dir`, naturally sorted (hidden files skipped).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| VideoError::io(dir, e))?;
    let mut files = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| VideoError::io(dir, e))?;
        let path = entry.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if name.starts_with('.') || !path.is_file() {
            continue;
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(VideoError::EmptyFolder {
            path: dir.to_path_buf(),
        });
    }
    files.sort_by(|a, b| {
        natural_cmp(
            &a.file_name().unwrap_or_default().to_string_lossy(),
            &b.file_name().unwrap_or_default().to_string_lossy(),
        )
    });
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec![
            "img10.png",
            "img2.png",
            "IMG1.png",
            "img02.png",
            "a.png",
            "img1b.png",
        ];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            [
                "a.png",
                "IMG1.png",
                "img1b.png",
                "img02.png",
                "img2.png",
                "img10.png"
            ]
        );
        assert_eq!(natural_cmp("frame_000100", "frame_99"), Ordering::Greater);
    }

    #[test]
    fn lists_only_images_sorted() {
        let d = tempfile::tempdir().unwrap();
        for n in ["f10.png", "f9.JPG", "f1.jpeg", "notes.txt", ".hidden.png"] {
            std::fs::write(d.path().join(n), b"x").unwrap();
        }
        let names: Vec<String> = list_images(d.path())
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["f1.jpeg", "f9.JPG", "f10.png"]);
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            list_images(empty.path()),
            Err(VideoError::EmptyFolder { .. })
        ));
    }
}
