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

/// The PNG/JPEG files directly inside `dir`: those with UTF-8 names, naturally sorted (hidden
/// files skipped), and those whose names are not UTF-8, in byte order. Frames are named by their
/// file names and database image names are UTF-8 text, so the second list cannot be used; the
/// caller says so (see [`crate::FrameSource::unusable_files`]). Errors when the first list is empty.
pub fn list_images_split(dir: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let rd = std::fs::read_dir(dir).map_err(|e| VideoError::io(dir, e))?;
    let mut files = Vec::new();
    let mut not_utf8 = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| VideoError::io(dir, e))?;
        let path = entry.path();
        let Some(name) = path.file_name() else {
            continue;
        };
        if name.as_encoded_bytes().starts_with(b".") || !path.is_file() {
            continue;
        }
        // An extension that is not UTF-8 is none of these (the lossy form cannot match either).
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            continue;
        }
        if name.to_str().is_some() {
            files.push(path);
        } else {
            not_utf8.push(path);
        }
    }
    not_utf8.sort();
    if files.is_empty() {
        return Err(match not_utf8.first() {
            None => VideoError::EmptyFolder {
                path: dir.to_path_buf(),
            },
            Some(example) => VideoError::NoUsableImages {
                path: dir.to_path_buf(),
                count: not_utf8.len(),
                example: example.clone(),
            },
        });
    }
    files.sort_by(|a, b| {
        natural_cmp(
            &a.file_name().unwrap_or_default().to_string_lossy(),
            &b.file_name().unwrap_or_default().to_string_lossy(),
        )
    });
    Ok((files, not_utf8))
}

/// The usable PNG/JPEG files directly inside `dir`, naturally sorted (hidden files and files
/// whose names are not UTF-8 skipped; the crate's frame source reports the latter).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    list_images_split(dir).map(|(files, _)| files)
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
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt;
            let odd = std::ffi::OsStr::from_bytes(b"f5_\xff.png");
            std::fs::write(d.path().join(odd), b"x").unwrap();
            let (files, unusable) = list_images_split(d.path()).unwrap();
            assert_eq!(files.len(), 3);
            assert_eq!(unusable, vec![d.path().join(odd)]);
            let only = tempfile::tempdir().unwrap();
            std::fs::write(only.path().join(odd), b"x").unwrap();
            let e = list_images(only.path()).unwrap_err();
            assert!(
                matches!(e, VideoError::NoUsableImages { count: 1, .. }),
                "{e}"
            );
            assert!(e.to_string().contains("f5_\u{FFFD}.png"), "{e}");
        }
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            list_images(empty.path()),
            Err(VideoError::EmptyFolder { .. })
        ));
    }
}
