//! `endosfm batch`: many videos, one `endosfm reconstruct` job each, run here one after another
//! (`--engine local`) or as one Slurm job array (`--engine slurm`).
//!
//! The batch folder DIR is all the state there is: DIR/batch.json lists the jobs (job i is Slurm
//! array task i), DIR/<name>/ is job i's reconstruct OUT with its job.json (pending, running,
//! done or failed, the error's first line, times, exit code, engine, Slurm job id), and
//! DIR/slurm/ holds the array script, Slurm's output per task and every submission. A job is
//! done when its OUT holds a finished run of exactly its input and options (reconstruct's
//! stages.json fingerprints), so a rerun of `batch run` runs only what is missing or failed,
//! and reconstruct itself resumes a job from its last finished stage. There is no scheduler of
//! our own: Slurm schedules, and each task writes only its own folder.

mod manifest;
mod slurm;
pub(crate) mod state;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

use crate::commands::UsageError;
use crate::lock::{file_lock_path, Access, InUse, Lock};
use crate::GlobalArgs;
use state::{BatchFile, Job, JobState, Kind, State, Submission};

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:
  endosfm batch run archive.toml --out runs                      # every video here, one after another
  endosfm batch run archive.toml --out runs --engine slurm --partition cpu --time 04:00:00 --cpus 8 --mem 16G
  endosfm batch status runs                                      # one line per job
  endosfm batch run archive.toml --out runs --engine slurm --wait   # again: only the failed or missing jobs
  endosfm batch run archive.toml --out runs --engine slurm --chunk-frames 3000   # long videos in chunks

Manifest (TOML; relative paths are resolved against the manifest's folder):
  [slurm]                      # optional defaults for --partition, --time, --cpus, --mem
  partition = \"cpu\"
  [[video]]
  path = \"procedures/p001.mp4\"
  name = \"p001\"                # default: the file stem; the job's folder is DIR/<name>
  camera = \"OPENCV_FISHEYE\"
  camera-params = \"717.2,717.5,735.4,552.8,-0.139,-0.00124,0.00091,-4.1e-5\"
  set = [\"extract.max-keypoints=2000\", \"match.overlap=12\"]   # reconstruct --set
  chunk-frames = 3000          # chunks of 3000 decoded frames, one job each, then a merge job
  chunk-overlap = 60           # after them (Slurm: --dependency=afterok); see reconstruct --chunk-frames
  [[video]]
  path = \"procedures/p002.mp4\"
  camera-file = \"calib/cameras.txt\"
See docs/SCALING.md.")]
pub struct Args {
    #[command(subcommand)]
    command: Sub,
}

#[derive(Debug, clap::Subcommand)]
enum Sub {
    /// Run (or submit) every job of a manifest that is not done yet.
    Run(RunArgs),
    /// One line per job: done, failed (with its error), pending or running.
    Status(StatusArgs),
    /// Run job INDEX of a batch folder and record its job.json (what each Slurm array task runs).
    #[command(hide = true)]
    Job(JobArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Engine {
    /// On this machine, one job after another (always waits).
    Local,
    /// One Slurm job array (sbatch), a task per job.
    Slurm,
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// The manifest: TOML with one [[video]] table per video.
    manifest: PathBuf,
    /// The batch folder: DIR/<name>/ per job, DIR/batch.json, DIR/slurm/ (a rerun resumes).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Where the jobs run.
    #[arg(long, value_enum, default_value = "local")]
    engine: Engine,
    /// Slurm: block until every submitted task has ended; exit 1 if a job failed.
    #[arg(long)]
    wait: bool,
    /// Slurm partition (default: the manifest's [slurm] partition, else the cluster's default).
    #[arg(long, value_name = "P")]
    partition: Option<String>,
    /// Slurm time limit per job, e.g. 02:00:00 (default: the manifest's, else from the longest
    /// video's frame count and the measured cost per frame).
    #[arg(long, value_name = "HH:MM:SS")]
    time: Option<String>,
    /// CPUs per job (default: the manifest's, else 4).
    #[arg(long, value_name = "N")]
    cpus: Option<u32>,
    /// Memory per job, e.g. 8G (default: the manifest's, else 8G).
    #[arg(long, value_name = "SIZE")]
    mem: Option<String>,
    /// Chunk every video longer than 1.5 chunks whose manifest entry sets no `chunk-frames`:
    /// chunks of N decoded frames, one job each (array tasks with --engine slurm), then a merge
    /// job per video that runs after its chunks (Slurm: --dependency=afterok).
    #[arg(long, value_name = "N")]
    chunk_frames: Option<u64>,
    /// Decoded frames neighbouring chunks share (default: 60, at most a quarter of a chunk).
    #[arg(long, value_name = "N", requires = "chunk_frames")]
    chunk_overlap: Option<u64>,
}

#[derive(Debug, clap::Args)]
struct StatusArgs {
    /// The batch folder (`batch run --out`).
    dir: PathBuf,
}

#[derive(Debug, clap::Args)]
struct JobArgs {
    /// The batch folder.
    dir: PathBuf,
    /// The job's position in DIR/batch.json (the Slurm array index).
    #[arg(long, value_name = "I")]
    index: usize,
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        Sub::Run(a) => run_batch(a, global),
        Sub::Status(a) => status(&a.dir),
        Sub::Job(a) => run_job(&a.dir, a.index, global),
    }
}

/// Default CPUs and memory per job (docs/SCALING.md says how they were chosen).
const DEFAULT_CPUS: u32 = 4;
const DEFAULT_MEM: &str = "8G";
/// Wall-clock seconds per kept frame on one core, measured on this repository's rendered test
/// videos (docs/SCALING.md), and the factor the default time limit allows on top of it.
const SECONDS_PER_FRAME_CORE: f64 = 2.0;
const TIME_SAFETY: f64 = 3.0;
/// The default time limit never goes below this (start-up, model loading, a slow node).
const MIN_TIME_S: u64 = 30 * 60;

fn absolute(p: &Path) -> anyhow::Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("{}: cannot make it absolute", p.display()))
}

/// The frames a job will decode and keep (`extract.step`), as far as a quick probe tells: a
/// chunk's frames, a merge's whole video (where its last chunk ends: the plan probed it
/// already), a whole video's.
fn kept_frames(job: &Job) -> Option<u64> {
    let total = match (job.chunk, job.ranges.last()) {
        (Some((_, (a, b))), _) => b - a,
        (None, Some(&(_, end))) => end,
        (None, None) => decoded_frames(&job.video)?,
    };
    let step = job
        .video
        .set
        .iter()
        .rev()
        .find_map(|s| s.strip_prefix("extract.step="))
        .and_then(|s| s.parse::<u64>().ok())
        .filter(|&s| s > 0)
        .unwrap_or(1);
    Some(total.div_ceil(step))
}

/// The frames the video decodes, as far as a quick probe tells.
fn decoded_frames(job: &manifest::VideoJob) -> Option<u64> {
    let total = if job.input.is_dir() {
        let entries = std::fs::read_dir(&job.input).ok()?;
        entries
            .filter_map(Result::ok)
            .filter(|e| {
                let n = e.file_name().to_string_lossy().to_ascii_lowercase();
                n.ends_with(".png") || n.ends_with(".jpg") || n.ends_with(".jpeg")
            })
            .count() as u64
    } else {
        let tools = endosfm_video::FfmpegTools::locate().ok()?;
        endosfm_video::probe(&tools, &job.input)
            .ok()?
            .expected_frames()?
    };
    Some(total)
}

fn resources(
    a: &RunArgs,
    m: &manifest::Manifest,
    pending: &[&Job],
) -> anyhow::Result<slurm::Resources> {
    let cpus = a.cpus.or(m.slurm.cpus).unwrap_or(DEFAULT_CPUS);
    if cpus == 0 {
        return Err(UsageError("--cpus 0: a job needs at least one CPU".into()).into());
    }
    let mem = a
        .mem
        .clone()
        .or(m.slurm.mem.clone())
        .unwrap_or(DEFAULT_MEM.into());
    slurm::check_mem(&mem)?;
    let time = match a.time.clone().or(m.slurm.time.clone()) {
        Some(t) => t,
        None => {
            let frames = pending
                .iter()
                .filter_map(|j| kept_frames(j))
                .max()
                .unwrap_or(0);
            let seconds =
                frames as f64 * SECONDS_PER_FRAME_CORE * TIME_SAFETY / f64::from(cpus.min(8));
            let t = slurm::format_time((seconds.ceil() as u64).max(MIN_TIME_S));
            tracing::info!(
                "time limit per job {t}: the longest job keeps about {frames} frames, at \
                 {SECONDS_PER_FRAME_CORE} s per frame and core, x{TIME_SAFETY} (--time overrides)"
            );
            t
        }
    };
    slurm::check_time(&time)?;
    Ok(slurm::Resources {
        cpus,
        mem,
        time,
        partition: a.partition.clone().or(m.slurm.partition.clone()),
    })
}

/// The job's reconstruct settings, with the batch's seed.
fn job_global(global: &GlobalArgs, seed: u64) -> GlobalArgs {
    let mut g = global.clone();
    g.seed = seed;
    g
}

/// Whether someone holds job `name`'s lock (a `batch job` running it), and who.
fn job_lock_holder(dir: &Path, name: &str) -> Option<String> {
    let path = JobState::path(dir, name);
    if !path.exists() {
        return None;
    }
    match Lock::acquire(&path, &file_lock_path(&path), Access::Shared) {
        Ok(_) => None,
        Err(e) => Some(
            e.downcast_ref::<InUse>()
                .and_then(|u| u.owner.clone())
                .map_or("another process".into(), |p| format!("process {p}")),
        ),
    }
}

/// squeue answers, one call per array per pass.
#[derive(Default)]
struct Live(BTreeMap<String, anyhow::Result<BTreeSet<String>>>);

impl Live {
    fn task(&mut self, slurm_job_id: &str) -> Result<bool, String> {
        let array = slurm_job_id
            .split('_')
            .next()
            .unwrap_or(slurm_job_id)
            .to_string();
        let tasks = self
            .0
            .entry(array.clone())
            .or_insert_with(|| slurm::live_tasks(&array));
        match tasks {
            Ok(t) => Ok(t.contains(slurm_job_id)),
            Err(e) => Err(format!("{e:#}")),
        }
    }
}

/// A job's state as it really is: job.json, corrected for tasks that ended without saying so
/// (a killed local process: its lock is free; a Slurm task that left the queue while job.json
/// still says pending or running: time limit, out of memory, cancelled). The bool says whether it
/// was corrected (the caller may save it). `None`: never run.
fn effective(dir: &Path, name: &str, live: &mut Live) -> Option<(JobState, bool)> {
    let st = JobState::load(dir, name)?;
    if st.state.ended() {
        return Some((st, false));
    }
    let log = st
        .log
        .as_ref()
        .map_or(String::new(), |l| format!("; see {}", l.display()));
    match (&st.slurm_job_id, st.state) {
        (Some(id), _) => match live.task(id) {
            Ok(true) => Some((st, false)),
            Ok(false) => {
                // Asked Slurm first, so a task that ended since has written its job.json by now.
                let again = JobState::load(dir, name)?;
                if again.state.ended() {
                    return Some((again, false));
                }
                let mut failed = again;
                failed.error = Some(if failed.state == State::Pending {
                    format!("Slurm task {id} ended before the job started (cancelled or failed to start){log}")
                } else {
                    format!("Slurm task {id} ended without reporting (time limit, memory, node failure or cancelled?){log}")
                });
                failed.state = State::Failed;
                Some((failed, true))
            }
            Err(e) => {
                let mut s = st;
                s.error = Some(format!("cannot ask Slurm: {e}"));
                Some((s, false))
            }
        },
        (None, State::Running) => {
            if job_lock_holder(dir, name).is_some() {
                return Some((st, false));
            }
            let again = JobState::load(dir, name)?;
            if again.state.ended() {
                return Some((again, false));
            }
            let mut failed = again;
            failed.state = State::Failed;
            failed.error = Some(format!(
                "the process running it (pid {}) ended without reporting (killed?){log}",
                failed.pid.map_or("?".into(), |p| p.to_string())
            ));
            Some((failed, true))
        }
        _ => Some((st, false)),
    }
}

/// [`effective`] for job `i` of `batch`, and for a merge that Slurm cancelled because one of its
/// chunks failed (`--kill-on-invalid-dep`), the chunks that failed as its error.
fn effective_in(
    dir: &Path,
    batch: &BatchFile,
    i: usize,
    live: &mut Live,
) -> Option<(JobState, bool)> {
    let job = &batch.jobs[i];
    let (mut st, corrected) = effective(dir, &job.name(), live)?;
    if job.kind == Kind::Merge && st.state == State::Failed && st.started.is_none() {
        let failed: BTreeSet<usize> = job
            .after
            .iter()
            .copied()
            .filter(|&a| {
                effective(dir, &batch.jobs[a].name(), live)
                    .is_some_and(|(c, _)| c.state == State::Failed)
            })
            .collect();
        if let Some(why) = blocked(batch, job, &failed) {
            st.error = Some(why);
        }
    }
    Some((st, corrected))
}

fn describe(st: &JobState) -> String {
    let via = match &st.slurm_job_id {
        Some(id) => format!("slurm {id}"),
        None => st.engine.clone(),
    };
    match st.state {
        State::Done => format!(
            "{} ({via}{})",
            st.seconds
                .map_or("finished".into(), |s| format!("{s:.1} s")),
            st.ended
                .as_ref()
                .map_or(String::new(), |e| format!(", {e}"))
        ),
        State::Failed => format!(
            "{} (exit {}, {via})",
            st.error.as_deref().unwrap_or("unknown error"),
            st.exit_code.map_or("-".into(), |c| c.to_string())
        ),
        State::Running => format!(
            "since {} on {} ({via}){}",
            st.started.as_deref().unwrap_or("?"),
            st.host.as_deref().unwrap_or("?"),
            st.error
                .as_ref()
                .map_or(String::new(), |e| format!("; {e}"))
        ),
        State::Pending => match &st.slurm_job_id {
            Some(id) => format!(
                "queued in Slurm ({id}){}",
                st.error
                    .as_ref()
                    .map_or(String::new(), |e| format!("; {e}"))
            ),
            None => "not run yet".into(),
        },
    }
}

fn status(dir: &Path) -> anyhow::Result<()> {
    let batch = BatchFile::load(dir)?;
    let width = batch.jobs.iter().map(|j| j.name().len()).max().unwrap_or(0);
    let mut live = Live::default();
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for (i, job) in batch.jobs.iter().enumerate() {
        let name = &job.name();
        let (word, detail) = match effective_in(dir, &batch, i, &mut live) {
            Some((st, _)) => (st.state.word(), describe(&st)),
            None => ("pending", "not run yet".to_string()),
        };
        *counts.entry(word).or_default() += 1;
        println!("{name:<width$}  {word:<7}  {detail}");
    }
    let summary: Vec<String> = ["done", "failed", "running", "pending"]
        .iter()
        .filter_map(|w| counts.get(w).map(|n| format!("{n} {w}")))
        .collect();
    eprintln!("{} jobs: {}", batch.jobs.len(), summary.join(", "));
    Ok(())
}

fn run_batch(a: RunArgs, global: &GlobalArgs) -> anyhow::Result<()> {
    let mut m = manifest::read(&a.manifest)?;
    if let Some(n) = a.chunk_frames {
        if n > 0 {
            crate::commands::chunked::overlap_of(n, a.chunk_overlap)?;
        }
        for v in m.videos.iter_mut().filter(|v| v.chunk_frames.is_none()) {
            v.chunk_frames = Some(n);
            v.chunk_overlap = a.chunk_overlap;
        }
    }
    if a.out.exists() && !a.out.is_dir() {
        return Err(UsageError(format!(
            "--out {}: exists and is not a folder",
            a.out.display()
        ))
        .into());
    }
    if a.engine == Engine::Local
        && (a.partition.is_some() || a.time.is_some() || a.cpus.is_some() || a.mem.is_some())
    {
        tracing::warn!(
            "--partition, --time, --cpus and --mem are for --engine slurm; ignored here"
        );
    }
    if a.engine == Engine::Local && a.wait {
        tracing::debug!("--engine local always waits");
    }
    let dir = absolute(&a.out)?;
    let _lock = Lock::folder(&dir)?;

    // Tasks of an earlier submission still in Slurm would run the indices of the old job list.
    let submissions = state::load_submissions(&dir)?;
    let mut live = Live::default();
    let old = BatchFile::load(&dir).ok();
    for job in old.iter().flat_map(|b| &b.jobs) {
        let name = &job.name();
        if let Some((st, _)) = effective(&dir, name, &mut live) {
            if !st.state.ended() {
                if let Some(id) = &st.slurm_job_id {
                    bail!(
                        "{}: job '{name}' is still {} in Slurm ({id}): wait for it (`endosfm batch \
                         status {}`) or cancel it (scancel {})",
                        dir.display(),
                        st.state.word(),
                        dir.display(),
                        id.split('_').next().unwrap_or(id)
                    );
                }
                if st.state == State::Running {
                    if let Some(who) = job_lock_holder(&dir, name) {
                        bail!("{}: job '{name}' is running ({who})", dir.display());
                    }
                }
            }
        }
    }

    // Which videos run chunked, and their chunks (a probe of each video's frame count).
    let mut plans = Vec::with_capacity(m.videos.len());
    for v in &m.videos {
        let plan = crate::commands::chunked::plan(&v.reconstruct_args(&dir.join(&v.name)))
            .with_context(|| format!("video '{}' ({})", v.name, v.input.display()))?;
        plans.push(plan);
    }
    let batch = BatchFile::new(&absolute(&m.path)?, global.seed, &m.videos, &plans);
    let engine = match a.engine {
        Engine::Local => "local",
        Engine::Slurm => "slurm",
    };
    let job_g = job_global(global, batch.seed);
    let mut todo = Vec::new();
    let mut done = 0;
    for (i, job) in batch.jobs.iter().enumerate() {
        let name = &job.name();
        let up = is_up_to_date(&dir, job, &job_g).unwrap_or_else(|e| {
            tracing::debug!("{name}: {e:#}");
            false
        });
        let prev = JobState::load(&dir, name);
        if up {
            done += 1;
            if prev
                .as_ref()
                .is_none_or(|p| p.state != State::Done || p.index != i)
            {
                // Finished by an earlier run (or by reconstruct by hand): record it.
                let mut st = prev.unwrap_or_else(|| JobState::new(name, i, State::Done, engine));
                st.index = i;
                st.state = State::Done;
                st.error = None;
                st.exit_code = Some(0);
                st.save(&dir)?;
            }
            continue;
        }
        todo.push(i);
    }
    // The job list first: a task reads it as soon as it starts.
    batch.save(&dir)?;
    for &i in &todo {
        let name = &batch.jobs[i].name();
        let mut st = JobState::new(name, i, State::Pending, engine);
        if a.engine == Engine::Local {
            st.log = Some(dir.join(name).join("job.log"));
        }
        st.save(&dir)?;
    }
    eprintln!(
        "{} jobs: {done} done already, {} to run ({engine})",
        batch.jobs.len(),
        todo.len()
    );
    if todo.is_empty() {
        return Ok(());
    }
    match a.engine {
        Engine::Local => run_local(&dir, &batch, &todo, global),
        Engine::Slurm => {
            let pending: Vec<&Job> = todo.iter().map(|&i| &batch.jobs[i]).collect();
            let res = resources(&a, &m, &pending)?;
            let ids = submit(&dir, &batch, &todo, &res, global, submissions)?;
            if a.wait {
                wait(&dir, &batch, &todo, &ids)
            } else {
                eprintln!(
                    "submitted {} ({} jobs); `endosfm batch status {}` tells how they are doing",
                    ids.join(", "),
                    todo.len(),
                    dir.display()
                );
                Ok(())
            }
        }
    }
}

/// The reconstruct arguments of the video of `job`, into DIR/<video>.
fn video_args(dir: &Path, job: &Job) -> crate::commands::reconstruct::Args {
    job.video.reconstruct_args(&dir.join(&job.video.name))
}

/// Whether DIR holds the finished result of `job` for exactly its input and options.
fn is_up_to_date(dir: &Path, job: &Job, g: &GlobalArgs) -> anyhow::Result<bool> {
    let args = video_args(dir, job);
    match (job.kind, job.chunk) {
        (Kind::Chunk, Some((k, range))) => crate::commands::reconstruct::is_up_to_date(
            &crate::commands::chunked::chunk_args(&args, k, range),
            g,
        ),
        (Kind::Merge, _) => crate::commands::chunked::is_up_to_date(&args, &job.ranges, g),
        _ => crate::commands::reconstruct::is_up_to_date(&args, g),
    }
}

/// The verbosity flags to hand on to the jobs.
fn verbosity(global: &GlobalArgs) -> Vec<&'static str> {
    if global.quiet {
        vec!["-q"]
    } else {
        match global.verbose {
            0 => vec![],
            1 => vec!["-v"],
            _ => vec!["-vv"],
        }
    }
}

fn run_local(
    dir: &Path,
    batch: &BatchFile,
    todo: &[usize],
    global: &GlobalArgs,
) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("locating the endosfm executable")?;
    let mut failed = Vec::new();
    let mut failed_jobs = BTreeSet::new();
    for (k, &i) in todo.iter().enumerate() {
        let job = &batch.jobs[i];
        let name = &job.name();
        if let Some(why) = blocked(batch, job, &failed_jobs) {
            // A merge of chunks that failed: the chunks' own errors say what to mend.
            let mut st = JobState::new(name, i, State::Failed, "local");
            st.error = Some(why);
            st.ended = Some(state::now_utc());
            st.save(dir)?;
            eprintln!(
                "[{}/{}] {name}: failed {}",
                k + 1,
                todo.len(),
                describe(&st)
            );
            failed.push(name.clone());
            failed_jobs.insert(i);
            continue;
        }
        let log_path = dir.join(name).join("job.log");
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(verbosity(global));
        if let Some(n) = global.threads {
            cmd.arg("--threads").arg(n.to_string());
        }
        cmd.args(["batch", "job"])
            .arg(dir)
            .arg("--index")
            .arg(i.to_string());
        cmd.stdout(log.try_clone()?)
            .stderr(log)
            .stdin(std::process::Stdio::null());
        eprintln!(
            "[{}/{}] {name}: running (log {})",
            k + 1,
            todo.len(),
            log_path.display()
        );
        let status = cmd
            .status()
            .with_context(|| format!("starting {}", exe.display()))?;
        let mut st = JobState::load(dir, name)
            .unwrap_or_else(|| JobState::new(name, i, State::Pending, "local"));
        if !st.state.ended() {
            // Ended without writing its job.json (a signal, a crash before it started).
            st.state = State::Failed;
            st.exit_code = status.code();
            st.error = Some(format!(
                "endosfm batch job ended without reporting ({status}); see {}",
                log_path.display()
            ));
            st.ended = Some(state::now_utc());
            st.save(dir)?;
        }
        eprintln!(
            "[{}/{}] {name}: {} {}",
            k + 1,
            todo.len(),
            st.state.word(),
            describe(&st)
        );
        if st.state != State::Done {
            failed.push(name.clone());
            failed_jobs.insert(i);
        }
    }
    finish(dir, batch.jobs.len(), &failed)
}

/// Why a merge job cannot run: the names of the jobs it waits for that failed (`None`: it can).
fn blocked(batch: &BatchFile, job: &Job, failed: &BTreeSet<usize>) -> Option<String> {
    let names: Vec<String> = job
        .after
        .iter()
        .filter(|i| failed.contains(i))
        .map(|&i| batch.jobs[i].name())
        .collect();
    (!names.is_empty()).then(|| {
        format!(
            "not merged: {} failed (`batch run` again reruns {})",
            names.join(", "),
            if names.len() == 1 { "it" } else { "them" }
        )
    })
}

fn finish(dir: &Path, total: usize, failed: &[String]) -> anyhow::Result<()> {
    if failed.is_empty() {
        eprintln!("all {total} jobs done: {}", dir.display());
        Ok(())
    } else {
        bail!(
            "{} of {total} jobs failed ({}): `endosfm batch status {}` shows why; `batch run` again \
             reruns only them",
            failed.len(),
            failed.join(", "),
            dir.display()
        )
    }
}

/// Submits the jobs `todo`: one array for the whole videos and chunks, one dependent job per
/// merge. Everything is submitted held and released only once every job.json names its Slurm
/// job, so that no job starts before that is written. Returns the Slurm job ids.
fn submit(
    dir: &Path,
    batch: &BatchFile,
    todo: &[usize],
    res: &slurm::Resources,
    global: &GlobalArgs,
    mut submissions: Vec<Submission>,
) -> anyhow::Result<Vec<String>> {
    let exe = std::env::current_exe().context("locating the endosfm executable")?;
    let slurm_dir = dir.join("slurm");
    std::fs::create_dir_all(&slurm_dir)
        .with_context(|| format!("creating {}", slurm_dir.display()))?;
    let (merges, tasks): (Vec<usize>, Vec<usize>) = todo
        .iter()
        .partition(|&&i| batch.jobs[i].kind == Kind::Merge);
    let mut held: Vec<String> = Vec::new();
    let recorded = (|| -> anyhow::Result<()> {
        // Job index -> (Slurm job id, its output file).
        let mut ids: BTreeMap<usize, (String, PathBuf)> = BTreeMap::new();
        let mut sub = |script: &Path, target, after: &[String], indices: Vec<usize>| {
            let id = slurm::submit_held(script, dir, target, after)?;
            held.push(id.clone());
            submissions.push(Submission {
                job_id: id.clone(),
                indices,
                submitted: state::now_utc(),
                script: script.to_path_buf(),
            });
            anyhow::Ok(id)
        };
        if !tasks.is_empty() {
            let target = slurm::Target::Array(&tasks);
            let path = slurm_dir.join("batch.sbatch");
            let text = slurm::script(&exe, dir, target, res, &verbosity(global))?;
            crate::commands::write_atomically(&path, text.as_bytes())?;
            let id = sub(&path, target, &[], tasks.clone())?;
            for &i in &tasks {
                let out = slurm::task_output(dir, &id, Some(i));
                ids.insert(i, (format!("{id}_{i}"), out));
            }
        }
        for &i in &merges {
            let job = &batch.jobs[i];
            let after: Vec<String> = job
                .after
                .iter()
                .filter_map(|a| ids.get(a).map(|(id, _)| id.clone()))
                .collect();
            let target = slurm::Target::Single(i);
            let path = slurm_dir.join(format!("merge-{}.sbatch", job.video.name));
            let text = slurm::script(&exe, dir, target, res, &verbosity(global))?;
            crate::commands::write_atomically(&path, text.as_bytes())?;
            let id = sub(&path, target, &after, vec![i])?;
            let out = slurm::task_output(dir, &id, None);
            ids.insert(i, (id, out));
        }
        for (&i, (id, out)) in &ids {
            let mut st = JobState::new(&batch.jobs[i].name(), i, State::Pending, "slurm");
            st.slurm_job_id = Some(id.clone());
            st.log = Some(out.clone());
            st.save(dir)?;
        }
        state::save_submissions(dir, &submissions)?;
        held.iter().try_for_each(|id| slurm::release(id))
    })();
    if let Err(e) = recorded {
        held.iter().for_each(|id| slurm::cancel(id));
        return Err(e.context(format!("Slurm jobs {} cancelled", held.join(", "))));
    }
    tracing::info!(
        "submitted {} to Slurm ({} CPUs, {}, {}{}): {}",
        if merges.is_empty() {
            format!("array {}", slurm::array_spec(&tasks))
        } else {
            format!(
                "array {} and {} merge job(s) after their chunks",
                slurm::array_spec(&tasks),
                merges.len()
            )
        },
        res.cpus,
        res.mem,
        res.time,
        res.partition
            .as_ref()
            .map_or(String::new(), |p| format!(", partition {p}")),
        held.join(", ")
    );
    Ok(held)
}

/// How often `--wait` looks at the job files and asks squeue.
const POLL: Duration = Duration::from_secs(2);

fn wait(dir: &Path, batch: &BatchFile, todo: &[usize], ids: &[String]) -> anyhow::Result<()> {
    eprintln!(
        "submitted Slurm jobs {} ({} jobs); waiting for them",
        ids.join(", "),
        todo.len()
    );
    let mut open: BTreeSet<usize> = todo.iter().copied().collect();
    let mut failed = Vec::new();
    let t0 = Instant::now();
    while !open.is_empty() {
        let mut live = Live::default();
        for i in open.clone() {
            let name = &batch.jobs[i].name();
            let Some((st, corrected)) = effective_in(dir, batch, i, &mut live) else {
                continue;
            };
            if corrected {
                st.save(dir)?;
            }
            if st.state.ended() {
                eprintln!("{name}: {} {}", st.state.word(), describe(&st));
                if st.state == State::Failed {
                    failed.push(name.clone());
                }
                open.remove(&i);
            } else if let Some(e) = &st.error {
                tracing::debug!("{name}: {e}");
            }
        }
        if !open.is_empty() {
            std::thread::sleep(POLL);
        }
    }
    tracing::info!(
        "Slurm jobs {} ended after {:.1} s",
        ids.join(", "),
        t0.elapsed().as_secs_f64()
    );
    finish(dir, batch.jobs.len(), &failed)
}

/// `batch job DIR --index I`: runs job I, recording its job.json before and after.
fn run_job(dir: &Path, index: usize, global: &GlobalArgs) -> anyhow::Result<()> {
    let dir = absolute(dir)?;
    let batch = BatchFile::load(&dir)?;
    let Some(job) = batch.jobs.get(index) else {
        return Err(UsageError(format!(
            "--index {index}: {} has {} jobs (0 to {})",
            dir.join(state::BATCH_FILE).display(),
            batch.jobs.len(),
            batch.jobs.len().saturating_sub(1)
        ))
        .into());
    };
    let name = &job.name();
    let out = dir.join(name);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let job_file = JobState::path(&dir, name);
    // Never two runs of one job: the second leaves job.json to the first.
    let _lock = Lock::acquire(&job_file, &file_lock_path(&job_file), Access::Exclusive)?;
    let prev = JobState::load(&dir, name);
    let slurm_id = match (
        std::env::var("SLURM_ARRAY_JOB_ID"),
        std::env::var("SLURM_ARRAY_TASK_ID"),
    ) {
        (Ok(a), Ok(t)) => Some(format!("{a}_{t}")),
        // A merge is a job of its own.
        _ => std::env::var("SLURM_JOB_ID").ok(),
    };
    let mut st = JobState::new(
        name,
        index,
        State::Running,
        if slurm_id.is_some() { "slurm" } else { "local" },
    );
    st.log = prev.and_then(|p| p.log);
    st.slurm_job_id = slurm_id;
    st.started = Some(state::now_utc());
    st.host = state::host_name();
    st.pid = Some(std::process::id());
    st.save(&dir)?;

    let args = video_args(&dir, job);
    let g = job_global(global, batch.seed);
    let t = Instant::now();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match job.kind {
        Kind::Reconstruct => crate::commands::reconstruct::run(args, &g),
        Kind::Chunk => {
            let (k, range) = job.chunk.context("a chunk job without its chunk")?;
            crate::commands::chunked::run_chunk(&args, k, range, &g).map(|_| ())
        }
        Kind::Merge => {
            // Slurm's afterok is not proof: a dependency on a task cancelled while pending
            // counts as met, and the chunk's folder may hold an older run's database. A chunk
            // is done when its job.json says so: `batch run` marks it pending unless it was up
            // to date, and only a finished run marks it done (also one that found no model).
            let unfinished: Vec<String> = job
                .after
                .iter()
                .map(|&a| batch.jobs[a].name())
                .filter(|c| JobState::load(&dir, c).is_none_or(|st| st.state != State::Done))
                .collect();
            if !unfinished.is_empty() {
                bail!(
                    "not merged: {} did not finish (`endosfm batch status {}` says why; `batch \
                     run` again reruns what is missing)",
                    unfinished.join(", "),
                    dir.display()
                );
            }
            crate::commands::chunked::finish(&args, &job.ranges, &g)
        }
    }))
    .unwrap_or_else(|panic| {
        let msg = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "unknown panic".into());
        Err(anyhow::anyhow!("endosfm panicked (a bug): {msg}"))
    });
    st.seconds = Some(t.elapsed().as_secs_f64());
    st.ended = Some(state::now_utc());
    match &result {
        Ok(()) => {
            st.state = State::Done;
            st.exit_code = Some(0);
        }
        Err(e) => {
            st.state = State::Failed;
            st.exit_code = Some(i32::from(crate::commands::exit_code(e)));
            st.error = Some(manifest::first_line(e));
        }
    }
    st.save(&dir)?;
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_frames_of_chunks_and_merges_need_no_probe() {
        // No such file: a probe would find nothing, so the counts come from the plan's ranges.
        let video = manifest::VideoJob {
            name: "v".into(),
            input: PathBuf::from("/nonexistent/endosfm-test.mp4"),
            camera: None,
            camera_params: None,
            camera_file: None,
            set: vec!["extract.step=2".into()],
            chunk_frames: Some(300),
            chunk_overlap: Some(60),
        };
        let batch = BatchFile::new(
            Path::new("m.toml"),
            0,
            std::slice::from_ref(&video),
            &[Some(vec![(0, 300), (240, 541)])],
        );
        let kept: Vec<Option<u64>> = batch.jobs.iter().map(kept_frames).collect();
        assert_eq!(kept, vec![Some(150), Some(151), Some(271)]);
        let whole = BatchFile::new(Path::new("m.toml"), 0, &[video], &[None]);
        assert_eq!(kept_frames(&whole.jobs[0]), None);
    }
}
