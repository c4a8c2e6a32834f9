//! `endosfm view`: the run page, one self-contained HTML file (endosfm-eval's `report_page`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use endosfm_eval::report_page::{self, PageInfo, PageOptions};

use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "The page holds the sparse models of RUN/sparse/N (points in their colours, every \
segment's camera path and frustums; drag to rotate, wheel to zoom, click a point for its track length \
and reprojection error), the timeline of every decoded frame from RUN/frames.csv (registered in which \
segment, kept but not registered, dropped and why) and the stage times and mapper statistics of \
RUN/summary.json. It needs no network and no other file: open it from disk or send it.

Examples:
  endosfm view run1                       # writes run1/report.html
  endosfm view run1 --out /tmp/run1.html
  endosfm view run1 --max-points 50000    # a lighter page for a slow machine"
)]
pub struct Args {
    /// The output folder of `endosfm reconstruct` (or of `endosfm map` with frames.csv beside it).
    pub run: PathBuf,
    /// Where to write the page (default RUN/report.html).
    #[arg(long, value_name = "FILE.html")]
    pub out: Option<PathBuf>,
    /// At most this many points are embedded; beyond, a deterministic uniform subset (the page says so).
    #[arg(long, value_name = "N", default_value_t = report_page::DEFAULT_MAX_POINTS)]
    pub max_points: usize,
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    if args.max_points == 0 {
        return Err(super::UsageError("--max-points must be at least 1".into()).into());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("report.html"));
    let info = write_page_with(
        &args.run,
        &out,
        &PageOptions {
            max_points: args.max_points,
        },
    )?;
    tracing::info!(
        "{} segment(s), {} of {} points shown, {} timeline entries, {:.1} MB",
        info.segments,
        info.shown_points,
        info.total_points,
        info.timeline_entries,
        info.bytes as f64 / 1e6
    );
    println!("{}", out.display());
    Ok(())
}

/// Writes the page of the run folder `run` to `out` with the default options and returns its
/// path (for `endosfm reconstruct` to print at the end).
pub fn write_page(run: &Path, out: &Path) -> anyhow::Result<PathBuf> {
    write_page_with(run, out, &PageOptions::default())?;
    Ok(out.to_path_buf())
}

fn write_page_with(run: &Path, out: &Path, options: &PageOptions) -> anyhow::Result<PageInfo> {
    report_page::write_page(run, out, options)
        .with_context(|| format!("writing the page of {} to {}", run.display(), out.display()))
}
