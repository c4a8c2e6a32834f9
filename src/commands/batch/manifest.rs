//! The batch manifest: a TOML file of `[[video]]` tables and optional `[slurm]` defaults, read
//! and checked whole before any job runs. Every error is one line naming the manifest, the line
//! and the key.
//!
//! ```toml
//! [slurm]
//! partition = "cpu"
//! time = "02:00:00"
//! cpus = 8
//! mem = "16G"
//!
//! [[video]]
//! path = "procedures/p001.mp4"        # relative to the manifest's folder
//! name = "p001"                       # default: the file stem; unique; the job's folder DIR/<name>
//! camera = "OPENCV_FISHEYE"
//! camera-params = "717.2,717.5,735.4,552.8,-0.139,-0.00124,0.00091,-4.1e-5"
//! set = ["extract.max-keypoints=2000"]
//! chunk-frames = 3000                 # optional: chunks of 3000 decoded frames, one job each,
//! chunk-overlap = 60                  #   then a merge job (reconstruct --chunk-frames/--chunk-overlap)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::commands::UsageError;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    #[serde(default)]
    video: Vec<Spanned<Video>>,
    #[serde(default)]
    slurm: Option<SlurmDefaults>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct Video {
    path: Spanned<String>,
    name: Option<Spanned<String>>,
    camera: Option<Spanned<String>>,
    camera_params: Option<Spanned<String>>,
    camera_file: Option<Spanned<String>>,
    #[serde(default)]
    set: Vec<Spanned<String>>,
    chunk_frames: Option<Spanned<u64>>,
    chunk_overlap: Option<Spanned<u64>>,
}

/// `[slurm]`: resource defaults for every job of the manifest (command-line flags override them).
#[derive(Debug, Default, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmDefaults {
    pub partition: Option<String>,
    pub time: Option<String>,
    pub cpus: Option<u32>,
    pub mem: Option<String>,
}

/// One video of the manifest, resolved and checked: what its job runs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VideoJob {
    /// Unique within the batch; the job's folder is DIR/<name>.
    pub name: String,
    /// Absolute path of the video file or frame folder.
    pub input: PathBuf,
    pub camera: Option<String>,
    pub camera_params: Option<String>,
    /// Absolute path of a COLMAP cameras.txt (passed as `--set extract.camera-file=...`).
    pub camera_file: Option<PathBuf>,
    /// The reconstruct `--set` strings, in order.
    pub set: Vec<String>,
    /// `reconstruct --chunk-frames`: chunks of this many decoded frames, each its own job.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_frames: Option<u64>,
    /// `reconstruct --chunk-overlap`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_overlap: Option<u64>,
}

/// A read and checked manifest.
#[derive(Debug)]
pub struct Manifest {
    pub path: PathBuf,
    pub videos: Vec<VideoJob>,
    pub slurm: SlurmDefaults,
}

/// Line (1-based) of a byte offset in `text`.
fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// Names that would collide with the batch's own files in DIR.
const RESERVED: [&str; 3] = ["slurm", "batch.json", "logs"];

/// A usage error (exit code 2) with `msg`.
fn usage(msg: String) -> anyhow::Error {
    UsageError(msg).into()
}

/// The manifest's text and folder, for locating errors and resolving paths.
struct Source<'a> {
    path: &'a Path,
    text: &'a str,
    /// Absolute folder of the manifest, against which relative paths resolve.
    folder: PathBuf,
}

impl Source<'_> {
    /// "manifest:line" of a span.
    fn at(&self, span: std::ops::Range<usize>) -> String {
        format!("{}:{}", self.path.display(), line_of(self.text, span.start))
    }

    /// `p` against the manifest's folder unless absolute.
    fn resolve(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.folder.join(p)
        }
    }
}

/// Reads and checks the manifest at `path`: its syntax and keys, every path (relative ones against
/// the manifest's folder), unique names, the camera options and every `set` string (parsed as
/// `reconstruct` parses its stage options). Nothing is run or written.
pub fn read(path: &Path) -> anyhow::Result<Manifest> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| usage(format!("manifest {}: {e}", path.display())))?;
    let file: File = toml::from_str(&text).map_err(|e| {
        let line = e
            .span()
            .map_or(String::new(), |s| format!(":{}", line_of(&text, s.start)));
        let message = e.message().lines().next().unwrap_or("").trim().to_string();
        usage(format!("{}{line}: {message}", path.display()))
    })?;
    if file.video.is_empty() {
        return Err(usage(format!(
            "{}: no [[video]] tables (each needs at least `path = \"...\"`)",
            path.display()
        )));
    }
    let folder = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let folder =
        std::path::absolute(folder).map_err(|e| usage(format!("{}: {e}", folder.display())))?;
    let source = Source {
        path,
        text: &text,
        folder,
    };

    // Job name -> line of its [[video]] table.
    let mut names: BTreeMap<String, usize> = BTreeMap::new();
    let mut videos = Vec::with_capacity(file.video.len());
    for entry in &file.video {
        videos.push(read_video(&source, entry, &mut names)?);
    }
    Ok(Manifest {
        path: path.to_path_buf(),
        videos,
        slurm: file.slurm.unwrap_or_default(),
    })
}

/// One `[[video]]` table checked into its job; `names` holds the names taken so far.
fn read_video(
    source: &Source,
    entry: &Spanned<Video>,
    names: &mut BTreeMap<String, usize>,
) -> anyhow::Result<VideoJob> {
    let table_line = line_of(source.text, entry.span().start);
    let v = entry.get_ref();
    let input = source.resolve(v.path.get_ref());
    if !input.exists() {
        return Err(usage(format!(
            "{}: path: no such video file or frame folder: {}",
            source.at(v.path.span()),
            input.display()
        )));
    }
    let name = job_name(source, v, &input, table_line, names)?;
    let camera_file = camera_file(source, v)?;
    let job = VideoJob {
        name,
        input,
        camera: v.camera.as_ref().map(|c| c.get_ref().clone()),
        camera_params: v.camera_params.as_ref().map(|c| c.get_ref().clone()),
        camera_file,
        set: v.set.iter().map(|s| s.get_ref().clone()).collect(),
        chunk_frames: v.chunk_frames.as_ref().map(|c| *c.get_ref()),
        chunk_overlap: v.chunk_overlap.as_ref().map(|c| *c.get_ref()),
    };
    check_chunking(source, v, &job)?;
    check_sets(source, v, &job, table_line)?;
    Ok(job)
}

/// The job's name (`name`, else the input's file stem), checked as a folder name and unique.
fn job_name(
    source: &Source,
    v: &Video,
    input: &Path,
    table_line: usize,
    names: &mut BTreeMap<String, usize>,
) -> anyhow::Result<String> {
    let (name, name_at) = match &v.name {
        Some(n) => (n.get_ref().clone(), source.at(n.span())),
        None => (
            input
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            source.at(v.path.span()),
        ),
    };
    if name.is_empty()
        || name.starts_with('.')
        || name.contains(['/', '\\'])
        || RESERVED.contains(&name.as_str())
    {
        return Err(usage(format!(
            "{name_at}: name: '{name}' cannot be a job's folder name (no '/', no leading '.', \
             not {})",
            RESERVED.join(", ")
        )));
    }
    if let Some(first) = names.insert(name.clone(), table_line) {
        return Err(usage(format!(
            "{name_at}: name: '{name}' is also the name of the video at line {first} (names \
             must be unique: set `name = \"...\"`)"
        )));
    }
    Ok(name)
}

/// The camera options checked together; returns the resolved `camera-file`, if any.
fn camera_file(source: &Source, v: &Video) -> anyhow::Result<Option<PathBuf>> {
    if let (Some(p), None) = (&v.camera_params, &v.camera) {
        return Err(usage(format!(
            "{}: camera-params needs camera (the COLMAP model the parameters belong to)",
            source.at(p.span())
        )));
    }
    let Some(f) = &v.camera_file else {
        return Ok(None);
    };
    if v.camera.is_some() || v.camera_params.is_some() {
        return Err(usage(format!(
            "{}: camera-file excludes camera and camera-params",
            source.at(f.span())
        )));
    }
    let p = source.resolve(f.get_ref());
    if !p.is_file() {
        return Err(usage(format!(
            "{}: camera-file: no such file: {}",
            source.at(f.span()),
            p.display()
        )));
    }
    Ok(Some(p))
}

/// `chunk-overlap` needs `chunk-frames`, and both must make valid chunks.
fn check_chunking(source: &Source, v: &Video, job: &VideoJob) -> anyhow::Result<()> {
    if let Some(o) = &v.chunk_overlap {
        match job.chunk_frames {
            None | Some(0) => {
                return Err(usage(format!(
                    "{}: chunk-overlap needs chunk-frames (the chunk length)",
                    source.at(o.span())
                )))
            }
            Some(n) => {
                if let Err(e) = crate::commands::chunked::overlap_of(n, job.chunk_overlap) {
                    return Err(usage(format!("{}: {}", source.at(o.span()), e.0)));
                }
            }
        }
    } else if let (Some(c), Some(n)) = (&v.chunk_frames, job.chunk_frames) {
        if n > 0 {
            if let Err(e) = crate::commands::chunked::overlap_of(n, None) {
                return Err(usage(format!(
                    "{}: chunk-frames: {}",
                    source.at(c.span()),
                    e.0
                )));
            }
        }
    }
    Ok(())
}

/// Each `set` string alone, so that the error names its line; then the job's options together.
fn check_sets(source: &Source, v: &Video, job: &VideoJob, table_line: usize) -> anyhow::Result<()> {
    for s in &v.set {
        let mut one = job.clone();
        one.set = vec![s.get_ref().clone()];
        one.camera_file = None;
        if let Err(e) =
            crate::commands::reconstruct::check_options(&one.reconstruct_args(Path::new(".")))
        {
            return Err(usage(format!(
                "{}: set: {}",
                source.at(s.span()),
                first_line(&e)
            )));
        }
    }
    if let Err(e) =
        crate::commands::reconstruct::check_options(&job.reconstruct_args(Path::new(".")))
    {
        return Err(usage(format!(
            "{}:{table_line}: video '{}': {}",
            source.path.display(),
            job.name,
            first_line(&e)
        )));
    }
    Ok(())
}

/// An error and its causes on one line (the first line of each).
pub fn first_line(e: &anyhow::Error) -> String {
    let text = format!("{e:#}");
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    let mut out = lines.next().unwrap_or("").to_string();
    // clap renders "error: ..." first and usage below it: the first line is the message.
    if let Some(rest) = out.strip_prefix("error: ") {
        out = rest.to_string();
    }
    out.replace("error: ", "")
}

impl VideoJob {
    /// The `endosfm reconstruct` arguments of this job, into `out`.
    pub fn reconstruct_args(&self, out: &Path) -> crate::commands::reconstruct::Args {
        let mut set = Vec::with_capacity(self.set.len() + 1);
        if let Some(f) = &self.camera_file {
            set.push(format!("extract.camera-file={}", f.display()));
        }
        set.extend(self.set.iter().cloned());
        crate::commands::reconstruct::Args {
            input: self.input.clone(),
            out: out.to_path_buf(),
            camera: self.camera.clone(),
            camera_params: self.camera_params.clone(),
            model: None,
            overlap: None,
            pairs: None,
            max_side: None,
            step: None,
            ort_lib: None,
            config: None,
            set,
            force: false,
            preset: crate::commands::reconstruct::Preset::Exhaustive,
            chunk_frames: self.chunk_frames,
            chunk_overlap: self.chunk_overlap,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("m.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    fn err(path: &Path) -> String {
        format!("{:#}", read(path).unwrap_err())
    }

    #[test]
    fn resolves_paths_and_names_and_rejects_bad_entries_naming_the_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.mp4"), b"x").unwrap();
        std::fs::write(dir.path().join("cams.txt"), b"x").unwrap();
        let m = read(&manifest(
            dir.path(),
            "[slurm]\ncpus = 2\n\n[[video]]\npath = \"a.mp4\"\ncamera = \"PINHOLE\"\n\
             camera-params = \"1,1,1,1\"\nset = [\"match.overlap=4\"]\n\n\
             [[video]]\npath = \"a.mp4\"\nname = \"second\"\ncamera-file = \"cams.txt\"\n",
        ))
        .unwrap();
        assert_eq!(m.videos.len(), 2);
        assert_eq!(m.videos[0].name, "a");
        assert!(m.videos[0].input.is_absolute());
        assert_eq!(
            m.videos[1].camera_file.as_deref(),
            Some(&*dir.path().join("cams.txt"))
        );
        assert_eq!(m.slurm.cpus, Some(2));

        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\n\n[[video]]\npath = \"a.mp4\"\n",
        ));
        assert!(
            e.contains("m.toml:5: name: 'a'") && e.contains("line 1"),
            "{e}"
        );
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\n\n[[video]]\npath = \"nope.mp4\"\n",
        ));
        assert!(e.contains("m.toml:5: path: no such video file"), "{e}");
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\ncolour = 1\n",
        ));
        assert!(e.contains("m.toml:3:") && e.contains("colour"), "{e}");
        assert!(!e.contains('\n'), "{e}");
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\nset = [\"match.overlap=4\",\n  \"extract.bogus=1\"]\n",
        ));
        assert!(e.contains("m.toml:4: set:") && e.contains("bogus"), "{e}");
        assert!(!e.contains('\n'), "{e}");
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\ncamera-params = \"1,2\"\n",
        ));
        assert!(e.contains("m.toml:3: camera-params needs camera"), "{e}");
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\nname = \"slurm\"\n",
        ));
        assert!(e.contains("m.toml:3: name"), "{e}");
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\nchunk-overlap = 10\n",
        ));
        assert!(
            e.contains("m.toml:3: chunk-overlap needs chunk-frames"),
            "{e}"
        );
        let e = err(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\nchunk-frames = 100\nchunk-overlap = 100\n",
        ));
        assert!(e.contains("m.toml:4:") && e.contains("smaller than"), "{e}");
        let m = read(&manifest(
            dir.path(),
            "[[video]]\npath = \"a.mp4\"\nchunk-frames = 100\n",
        ))
        .unwrap();
        assert_eq!(m.videos[0].chunk_frames, Some(100));
        let args = m.videos[0].reconstruct_args(Path::new("out"));
        assert_eq!((args.chunk_frames, args.chunk_overlap), (Some(100), None));
        let e = err(&manifest(dir.path(), "# nothing\n"));
        assert!(e.contains("no [[video]]"), "{e}");
        let e = err(&manifest(dir.path(), "[[video]\n"));
        assert!(e.contains("m.toml:1:"), "{e}");
    }
}
