//! What a batch folder holds: DIR/batch.json (the job list, written by `batch run`), one
//! DIR/<name>/job.json per job (its state, written by whoever runs it) and, for Slurm,
//! DIR/slurm/submissions.json (every array submitted). All written through a temporary file
//! and a rename.

use std::path::{Path, PathBuf};

use anyhow::Context;

use super::manifest::VideoJob;
use crate::commands::write_atomically;

pub const BATCH_FILE: &str = "batch.json";
pub const JOB_FILE: &str = "job.json";
/// 2: job kinds chunk and merge.
const LAYOUT: u32 = 2;

/// What a job runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// One whole `endosfm reconstruct` of the video into DIR/<video>.
    Reconstruct,
    /// One chunk of a chunked video (`chunk-frames`) into DIR/<video>/chunks/NNN.
    Chunk,
    /// The merge of a chunked video's chunks into DIR/<video>, after the jobs in `after`.
    Merge,
}

/// One job of a batch. A video is one `Reconstruct` job, or, when it is chunked, one `Chunk` job
/// per chunk (Slurm array tasks like the whole videos) and a `Merge` job that runs after them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Job {
    pub kind: Kind,
    #[serde(flatten)]
    pub video: VideoJob,
    /// `Chunk`: the chunk's position and its decoded frames [a, b).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk: Option<(usize, (u64, u64))>,
    /// `Merge`: every chunk's decoded frames, in order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ranges: Vec<(u64, u64)>,
    /// `Merge`: the indices of the jobs it waits for (its chunks).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub after: Vec<usize>,
}

impl Job {
    /// The job's name and folder under DIR: the video's name, or `<video>/chunks/NNN` for a chunk
    /// (where chunked reconstruct puts it).
    pub fn name(&self) -> String {
        match self.chunk {
            Some((k, _)) => format!("{}/chunks/{k:03}", self.video.name),
            None => self.video.name.clone(),
        }
    }

    /// Whether the job stands for a whole video (its run folder is DIR/<video>), not for a chunk.
    pub fn is_video(&self) -> bool {
        self.kind != Kind::Chunk
    }
}

/// DIR/batch.json: the jobs in index order (the Slurm array index is the position here).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BatchFile {
    pub layout: u32,
    /// The endosfm that wrote it.
    pub endosfm: String,
    /// The manifest it came from.
    pub manifest: PathBuf,
    /// `--seed` of every job.
    pub seed: u64,
    pub jobs: Vec<Job>,
}

impl BatchFile {
    /// The jobs of `videos`; `chunks[i]` is video i's chunk ranges when it runs chunked.
    pub fn new(
        manifest: &Path,
        seed: u64,
        videos: &[VideoJob],
        chunks: &[Option<Vec<(u64, u64)>>],
    ) -> BatchFile {
        let mut jobs = Vec::new();
        for (video, ranges) in videos.iter().zip(chunks) {
            let job = |kind| Job {
                kind,
                video: video.clone(),
                chunk: None,
                ranges: Vec::new(),
                after: Vec::new(),
            };
            match ranges {
                None => jobs.push(job(Kind::Reconstruct)),
                Some(ranges) => {
                    let first = jobs.len();
                    for (k, r) in ranges.iter().enumerate() {
                        jobs.push(Job {
                            chunk: Some((k, *r)),
                            ..job(Kind::Chunk)
                        });
                    }
                    jobs.push(Job {
                        ranges: ranges.clone(),
                        after: (first..first + ranges.len()).collect(),
                        ..job(Kind::Merge)
                    });
                }
            }
        }
        BatchFile {
            layout: LAYOUT,
            endosfm: crate::VERSION.to_string(),
            manifest: manifest.to_path_buf(),
            seed,
            jobs,
        }
    }

    pub fn load(dir: &Path) -> anyhow::Result<BatchFile> {
        let path = dir.join(BATCH_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{}: not a batch folder (run `endosfm batch run MANIFEST --out DIR` first)",
                path.display()
            )
        })?;
        let file: BatchFile = serde_json::from_str(&text)
            .with_context(|| format!("{}: damaged or from another endosfm", path.display()))?;
        // Layout 1 had whole-video jobs only, which read the same.
        if !(1..=LAYOUT).contains(&file.layout) {
            anyhow::bail!(
                "{}: layout {}, this endosfm reads {LAYOUT} (run `batch run` again to rewrite it)",
                path.display(),
                file.layout
            );
        }
        Ok(file)
    }

    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        write_atomically(
            &dir.join(BATCH_FILE),
            (serde_json::to_string_pretty(self)? + "\n").as_bytes(),
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    Pending,
    Running,
    Done,
    Failed,
}

impl State {
    pub fn ended(self) -> bool {
        matches!(self, State::Done | State::Failed)
    }
    pub fn word(self) -> &'static str {
        match self {
            State::Pending => "pending",
            State::Running => "running",
            State::Done => "done",
            State::Failed => "failed",
        }
    }
}

/// DIR/<name>/job.json.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JobState {
    pub name: String,
    pub index: usize,
    pub state: State,
    /// "local" or "slurm".
    pub engine: String,
    /// The error's first line (its causes joined), when failed.
    #[serde(default)]
    pub error: Option<String>,
    /// UTC, RFC 3339.
    #[serde(default)]
    pub started: Option<String>,
    #[serde(default)]
    pub ended: Option<String>,
    #[serde(default)]
    pub seconds: Option<f64>,
    /// The exit code of the job (0 done, 1 bad input, 2 usage, as endosfm's).
    #[serde(default)]
    pub exit_code: Option<i32>,
    /// The Slurm job id of the array task ("ARRAY_TASK").
    #[serde(default)]
    pub slurm_job_id: Option<String>,
    #[serde(default)]
    pub host: Option<String>,
    #[serde(default)]
    pub pid: Option<u32>,
    /// Where the job's log goes.
    #[serde(default)]
    pub log: Option<PathBuf>,
}

impl JobState {
    pub fn new(name: &str, index: usize, state: State, engine: &str) -> JobState {
        JobState {
            name: name.to_string(),
            index,
            state,
            engine: engine.to_string(),
            error: None,
            started: None,
            ended: None,
            seconds: None,
            exit_code: None,
            slurm_job_id: None,
            host: None,
            pid: None,
            log: None,
        }
    }

    pub fn path(dir: &Path, name: &str) -> PathBuf {
        dir.join(name).join(JOB_FILE)
    }

    /// `None` when there is none (never run) or it cannot be read.
    pub fn load(dir: &Path, name: &str) -> Option<JobState> {
        let text = std::fs::read_to_string(Self::path(dir, name)).ok()?;
        serde_json::from_str(&text).ok()
    }

    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let path = Self::path(dir, &self.name);
        std::fs::create_dir_all(path.parent().expect("DIR/<name>"))
            .with_context(|| format!("creating {}", dir.join(&self.name).display()))?;
        write_atomically(
            &path,
            (serde_json::to_string_pretty(self)? + "\n").as_bytes(),
        )
    }
}

/// One `sbatch` of this batch (the array, or one merge job): DIR/slurm/submissions.json holds them all, oldest first.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Submission {
    /// The Slurm job id: the array's, or a merge job's.
    #[serde(alias = "array_id")]
    pub job_id: String,
    pub indices: Vec<usize>,
    pub submitted: String,
    pub script: PathBuf,
}

pub fn submissions_path(dir: &Path) -> PathBuf {
    dir.join("slurm").join("submissions.json")
}

pub fn load_submissions(dir: &Path) -> anyhow::Result<Vec<Submission>> {
    let path = submissions_path(dir);
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            serde_json::from_str(&text).with_context(|| format!("{}: damaged", path.display()))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

pub fn save_submissions(dir: &Path, all: &[Submission]) -> anyhow::Result<()> {
    write_atomically(
        &submissions_path(dir),
        (serde_json::to_string_pretty(all)? + "\n").as_bytes(),
    )
}

/// Now, in UTC, as RFC 3339 (`2025-01-31T12:00:00Z`).
pub fn now_utc() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    rfc3339(secs)
}

fn rfc3339(secs: i64) -> String {
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// This machine's short host name (for job.json).
pub fn host_name() -> Option<String> {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname").ok()?;
    let name = name.trim();
    (!name.is_empty()).then(|| name.split('.').next().unwrap_or(name).to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunked_video_is_chunk_jobs_then_a_merge_after_them() {
        let video = |name: &str| VideoJob {
            name: name.into(),
            input: PathBuf::from(format!("/v/{name}.mp4")),
            camera: None,
            camera_params: None,
            camera_file: None,
            set: Vec::new(),
            chunk_frames: None,
            chunk_overlap: None,
        };
        let ranges = vec![(0, 300), (240, 540)];
        let b = BatchFile::new(
            Path::new("/m.toml"),
            7,
            &[video("a"), video("b"), video("c")],
            &[None, Some(ranges.clone()), None],
        );
        let names: Vec<String> = b.jobs.iter().map(Job::name).collect();
        assert_eq!(names, ["a", "b/chunks/000", "b/chunks/001", "b", "c"]);
        let kinds: Vec<Kind> = b.jobs.iter().map(|j| j.kind).collect();
        use Kind::*;
        assert_eq!(kinds, [Reconstruct, Chunk, Chunk, Merge, Reconstruct]);
        assert_eq!(b.jobs[2].chunk, Some((1, (240, 540))));
        assert_eq!(
            (b.jobs[3].after.clone(), b.jobs[3].ranges.clone()),
            (vec![1, 2], ranges)
        );
        assert!(b.jobs[3].is_video() && !b.jobs[1].is_video());
        // What batch.json holds reads back the same.
        let text = serde_json::to_string(&b).unwrap();
        let back: BatchFile = serde_json::from_str(&text).unwrap();
        assert_eq!(back.jobs, b.jobs);
    }

    #[test]
    fn rfc3339_dates() {
        assert_eq!(super::rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(super::rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(super::rfc3339(1_735_689_599), "2024-12-31T23:59:59Z");
    }
}
