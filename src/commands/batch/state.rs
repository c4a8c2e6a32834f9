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
const LAYOUT: u32 = 1;

/// One job: one `endosfm reconstruct` of one input with its options, into DIR/<name>. A chunk of
/// a long video (issue #22, part 1) would be one more job of the same kind with its time span in
/// `set`; a merge would be another kind, run after the jobs it names.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Job {
    /// "reconstruct" (the only kind so far).
    pub kind: String,
    #[serde(flatten)]
    pub video: VideoJob,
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
    pub fn new(manifest: &Path, seed: u64, videos: &[VideoJob]) -> BatchFile {
        BatchFile {
            layout: LAYOUT,
            endosfm: crate::VERSION.to_string(),
            manifest: manifest.to_path_buf(),
            seed,
            jobs: videos
                .iter()
                .map(|v| Job {
                    kind: "reconstruct".into(),
                    video: v.clone(),
                })
                .collect(),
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
        if file.layout != LAYOUT {
            anyhow::bail!(
                "{}: layout {}, this endosfm reads {LAYOUT}",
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

/// One `sbatch` of this batch: DIR/slurm/submissions.json holds them all, oldest first.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Submission {
    pub array_id: String,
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
    #[test]
    fn rfc3339_dates() {
        assert_eq!(super::rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(super::rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(super::rfc3339(1_735_689_599), "2024-12-31T23:59:59Z");
    }
}
