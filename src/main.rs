//! `endosfm`: the command-line front end. Argument parsing, wiring and output only; the work is
//! done by the crates under `crates/`.

mod commands;
mod fingerprint;
mod lock;
mod progress;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// `endosfm --version`: the crate version and the commit the binary was built from (build.rs).
pub const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("ENDOSFM_COMMIT"),
    ")"
);

/// Structure from motion for endoscopy videos: learned features, COLMAP-compatible databases,
/// a native incremental mapper and COLMAP/PLY exports.
#[derive(Debug, Parser)]
#[command(name = "endosfm", version = VERSION, about, long_about = None, propagate_version = true)]
pub struct Cli {
    #[command(flatten)]
    pub global: GlobalArgs,
    #[command(subcommand)]
    pub command: Command,
}

/// Flags every subcommand accepts.
#[derive(Debug, Clone, clap::Args)]
pub struct GlobalArgs {
    /// More log output (-v: debug, -vv: trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Less output: warnings and errors only, no progress bars.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    pub quiet: bool,
    /// Worker threads (default: all cores).
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<usize>,
    /// Seed for every randomised step (RANSAC, sampling); the same input and seed give the same result.
    #[arg(long, global = true, default_value_t = 0)]
    pub seed: u64,
}

/// `--threads` is capped at this many threads per core: beyond it threads only cost memory and
/// start-up time (100,000 of them took minutes before the first frame).
const MAX_THREADS_PER_CORE: usize = 4;

fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

impl GlobalArgs {
    /// The number of worker threads to use: `--threads` (at most [`MAX_THREADS_PER_CORE`] per
    /// core) or all cores.
    pub fn threads(&self) -> usize {
        let cap = MAX_THREADS_PER_CORE * cores();
        self.threads
            .filter(|&n| n > 0)
            .map_or_else(cores, |n| n.min(cap))
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the whole pipeline on a video or a folder of frames: decode, select, mask, extract, match, map, export.
    Reconstruct(commands::reconstruct::Args),
    /// Decode a video, select frames, mask them and extract learned features into a COLMAP database.
    Extract(commands::extract::Args),
    /// Select image pairs, match features and verify them geometrically (two-view geometries).
    Match(commands::matching::Args),
    /// Refine the matched keypoints to sub-pixel accuracy by aligning image patches (before map).
    Refine(commands::refine::Args),
    /// Build sparse models (one per trackable colon segment) from a COLMAP database.
    Map(commands::map::Args),
    /// Pose the database's images that no model registers (frames between keyframes) against the models and add them.
    Localise(commands::localise::Args),
    /// Convert a COLMAP model to COLMAP binary, COLMAP text or PLY.
    Export(commands::export::Args),
    /// Compare two reconstructions (e.g. endosfm against a COLMAP SIFT run), metric for metric.
    Compare(commands::compare::Args),
    /// Evaluate matches or models (against ground truth or a reference model).
    Eval(commands::eval::Args),
    /// Synthetic colonoscopy scenes with exact ground truth: list and render.
    Scene(commands::scene::Args),
    /// Inspect COLMAP databases.
    Db(commands::db::Args),
    /// Inspect PLY point clouds.
    Ply(commands::ply::Args),
    /// Feature models: list, inspect, import user checkpoints.
    Model(commands::model::Args),
    /// Write a run's page: one self-contained HTML file with the 3D model, the video's timeline and the stage statistics.
    View(commands::view::Args),
    /// Batches of videos: one reconstruct job each, run here or as a Slurm job array; status per job.
    Batch(commands::batch::Args),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // Help and version go to stdout with exit 0; usage errors exit 2.
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    init_logging(&cli.global);
    if let Some(n) = cli.global.threads.filter(|&n| n > cli.global.threads()) {
        tracing::warn!(
            "--threads {n}: more than {MAX_THREADS_PER_CORE} per core on this machine's {} cores; using {}",
            cores(),
            cli.global.threads()
        );
    }
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(cli.global.threads())
        .build_global()
    {
        tracing::debug!("thread pool already initialised: {e}");
    }
    match commands::run(cli.command, &cli.global) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let code = commands::exit_code(&e);
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(code)
        }
    }
}

fn init_logging(global: &GlobalArgs) {
    use tracing_subscriber::EnvFilter;
    let default = match (global.quiet, global.verbose) {
        (true, _) => "warn",
        (false, 0) => "info",
        (false, 1) => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(progress::LogWriter::default)
        .with_target(false)
        .without_time()
        .init();
    progress::set_quiet(global.quiet);
}
