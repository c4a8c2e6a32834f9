//! `endosfm view`: the run page, one self-contained HTML file (endosfm-eval's `report_page`), or,
//! for a batch folder, its index page with a row per video (and each video's page).
//!
//! Decoding lives here: the thumbnails are frames of the run's input decoded again with the
//! extraction's decode options (from RUN/stages.json), as the point colours are; the eval crate
//! takes them in memory.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::Context;
use endosfm_eval::report_page::{self, IndexRow, PageInfo, PageOptions, Reference};
use endosfm_eval::{load_ground_truth, load_segments, AlignOptions, Segment};

use super::batch::state::{BatchFile, JobState, State};
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "The page holds the sparse models of RUN/sparse/N (points in their colours, every \
segment's camera path and frustums; drag to rotate, wheel to zoom, click a point for its track length \
and reprojection error), the timeline of every decoded frame from RUN/frames.csv (registered in which \
segment, keyframe or localised, kept but not registered, dropped and why) with thumbnails of the \
frames on hover, and the stage times and mapper statistics of RUN/summary.json. With --gt or \
--compare, the reference trajectory is aligned onto each segment (the Sim3 of `endosfm eval gt` / \
`endosfm compare`) and drawn beside ours, with the errors per frame as figures. It needs no network \
and no other file: open it from disk or send it.

RUN may also be a batch folder (`endosfm batch run ... --out DIR`): then DIR/index.html gets one row \
per video (status, frames registered, segments, time, a link to the video's report.html, written \
where missing).

Thumbnails decode the input again: `reconstruct` passes it; for `endosfm view RUN` give --input, \
or, in a batch folder, the manifest's input is used.

Examples:
  endosfm view run1                       # writes run1/report.html
  endosfm view run1 --input video.mp4     # with thumbnails of the frames
  endosfm view run1 --gt scene1           # a rendered scene's ground truth beside the model
  endosfm view run1 --compare colmap_run/sparse
  endosfm view batch1                     # batch1/index.html and every video's report.html
  endosfm view run1 --max-points 50000    # a lighter page for a slow machine"
)]
pub struct Args {
    /// The output folder of `endosfm reconstruct` (or of `endosfm map` with frames.csv beside it),
    /// or a batch folder (with batch.json).
    pub run: PathBuf,
    /// Where to write the page (default RUN/report.html; RUN/index.html for a batch folder).
    #[arg(long, value_name = "FILE.html")]
    pub out: Option<PathBuf>,
    /// At most this many points are drawn when the page opens (a deterministic uniform subset).
    #[arg(long, value_name = "N", default_value_t = report_page::DEFAULT_MAX_POINTS)]
    pub max_points: usize,
    /// At most this many points are embedded; those beyond --max-points load with "all points".
    #[arg(long, value_name = "N", default_value_t = report_page::DEFAULT_MAX_EMBEDDED_POINTS)]
    pub max_embedded_points: usize,
    /// The run's input (video or image folder), decoded again for the thumbnails.
    #[arg(long, value_name = "VIDEO")]
    pub input: Option<PathBuf>,
    /// No thumbnails (nothing decoded).
    #[arg(long)]
    pub no_thumbnails: bool,
    /// Ground truth: a rendered scene's folder (or its COLMAP model), as for `endosfm eval gt`.
    #[arg(long, value_name = "SCENE_DIR")]
    pub gt: Option<PathBuf>,
    /// Another run's models (e.g. COLMAP's sparse/), as for `endosfm compare`.
    #[arg(long, value_name = "COLMAP_MODEL_DIR")]
    pub compare: Option<PathBuf>,
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    if args.max_points == 0 {
        return Err(super::UsageError("--max-points must be at least 1".into()).into());
    }
    if args.run.join(super::batch::state::BATCH_FILE).is_file() {
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| args.run.join("index.html"));
        let rows = write_index(&args, &out, global)?;
        tracing::info!("{rows} video(s) in the index");
        println!("{}", out.display());
        return Ok(());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("report.html"));
    let input = if args.no_thumbnails {
        None
    } else {
        args.input.clone().or_else(|| batch_input(&args.run))
    };
    let options = PageOptions {
        references: references(&args)?,
        ..page_options(&args, global)
    };
    let info = write_page_with(&args.run, &out, options, input.as_deref())?;
    tracing::info!(
        "{} segment(s), {} of {} points shown, {} timeline entries, {} thumbnails, {} reference \
         path(s), {:.1} MB",
        info.segments,
        info.shown_points,
        info.total_points,
        info.timeline_entries,
        info.thumbnails,
        info.reference_paths,
        info.bytes as f64 / 1e6
    );
    println!("{}", out.display());
    Ok(())
}

/// The page options the flags set (no reference models).
fn page_options(args: &Args, global: &GlobalArgs) -> PageOptions {
    PageOptions {
        max_points: args.max_points,
        max_embedded_points: args.max_embedded_points,
        align: AlignOptions {
            seed: global.seed,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// Writes the page of the run folder `run` to `out` with the default options, thumbnails from
/// `input` when given, and returns its path (for `endosfm reconstruct` to print at the end).
pub fn write_page(run: &Path, out: &Path, input: Option<&Path>) -> anyhow::Result<PathBuf> {
    write_page_with(run, out, PageOptions::default(), input)?;
    Ok(out.to_path_buf())
}

fn write_page_with(
    run: &Path,
    out: &Path,
    mut options: PageOptions,
    input: Option<&Path>,
) -> anyhow::Result<PageInfo> {
    if let Some(input) = input {
        // A page without thumbnails beats no page: a failed decode is a warning.
        match decode_thumbnails(run, input) {
            Ok(t) => options.thumbnails = t,
            Err(e) => tracing::warn!("no thumbnails: {e:#}"),
        }
    }
    report_page::write_page(run, out, &options)
        .with_context(|| format!("writing the page of {} to {}", run.display(), out.display()))
}

fn references(args: &Args) -> anyhow::Result<Vec<Reference>> {
    let mut refs = Vec::new();
    if let Some(gt) = &args.gt {
        let model = load_ground_truth(gt)
            .with_context(|| format!("--gt {}: reading the ground truth", gt.display()))?;
        refs.push(Reference {
            label: "ground truth".into(),
            segments: vec![Segment {
                label: "gt".into(),
                path: gt.clone(),
                model,
            }],
        });
    }
    if let Some(dir) = &args.compare {
        let segments = load_segments(dir)
            .with_context(|| format!("--compare {}: reading the models", dir.display()))?;
        refs.push(Reference {
            label: "COLMAP".into(),
            segments,
        });
    }
    Ok(refs)
}

/// The extraction's flags as RUN/stages.json records them (flag -> values; a switch has none).
fn extract_flags(run: &Path) -> anyhow::Result<Vec<(String, Vec<String>)>> {
    let path = run.join("stages.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let log: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let Some(opts) = log
        .pointer("/stages/extract/options")
        .and_then(|o| o.as_object())
    else {
        return Ok(Vec::new());
    };
    Ok(opts
        .iter()
        .map(|(k, v)| {
            let values = v
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_str().map(str::to_string))
                        .collect()
                })
                .unwrap_or_default();
            (k.clone(), values)
        })
        .collect())
}

/// The decode options of the run's extraction (so that frame indices match frames.csv).
fn decode_options(run: &Path, input: &Path) -> anyhow::Result<endosfm_video::DecodeOptions> {
    let mut argv: Vec<OsString> = vec![
        input.as_os_str().to_os_string(),
        "--database".into(),
        run.join("database.db").into_os_string(),
    ];
    for (flag, values) in extract_flags(run)? {
        if values.is_empty() {
            argv.push(format!("--{flag}").into());
        }
        for v in values {
            argv.push(format!("--{flag}").into());
            argv.push(v.into());
        }
    }
    let command = <super::extract::Args as clap::Args>::augment_args(
        clap::Command::new("extract").no_binary_name(true),
    );
    let matches = command
        .try_get_matches_from(argv)
        .map_err(|e| anyhow::anyhow!("the extract options of stages.json: {}", e.render()))?;
    let args = <super::extract::Args as clap::FromArgMatches>::from_arg_matches(&matches)
        .map_err(|e| anyhow::anyhow!("the extract options of stages.json: {e}"))?;
    super::extract::decode_options(&args)
}

/// Decodes `input` again and keeps the frames that get a thumbnail (at most
/// [`report_page::MAX_THUMBNAILS`] of the frames in frames.csv), shrunk as they come.
fn decode_thumbnails(
    run: &Path,
    input: &Path,
) -> anyhow::Result<Vec<(u64, endosfm_video::image::RgbImage)>> {
    let frames = report_page::decoded_frames(run)?;
    let wanted = report_page::thumbnail_frames(&frames, report_page::MAX_THUMBNAILS);
    let Some(&last) = wanted.last() else {
        return Ok(Vec::new());
    };
    let opts = endosfm_video::DecodeOptions {
        rgb: true,
        ..decode_options(run, input)?
    };
    let source = endosfm_video::FrameSource::open(input, &opts)
        .with_context(|| format!("decoding {} for thumbnails", input.display()))?;
    let side = report_page::THUMBNAIL_SIDE;
    let mut out = Vec::with_capacity(wanted.len());
    for frame in source {
        let frame =
            frame.with_context(|| format!("decoding {} for thumbnails", input.display()))?;
        if wanted.contains(&frame.index) {
            if let Some(rgb) = &frame.rgb {
                let (w, h) = rgb.dimensions();
                let s = f64::from(side) / f64::from(w.max(h).max(1));
                let small = if s < 1.0 {
                    endosfm_video::image::imageops::thumbnail(
                        rgb,
                        ((f64::from(w) * s).round() as u32).max(1),
                        ((f64::from(h) * s).round() as u32).max(1),
                    )
                } else {
                    rgb.clone()
                };
                out.push((frame.index, small));
            }
        }
        if frame.index >= last {
            break;
        }
    }
    Ok(out)
}

/// The input of the batch job whose folder `run` is (DIR/<name> with DIR/batch.json).
fn batch_input(run: &Path) -> Option<PathBuf> {
    let dir = run.parent()?;
    let name = run.file_name()?.to_str()?;
    let batch = BatchFile::load(dir).ok()?;
    let job = batch
        .jobs
        .iter()
        .find(|j| j.is_video() && j.video.name == name)?;
    Some(job.video.input.clone())
}

/// The index page of the batch folder `args.run` (and the page of every finished video that has
/// none yet); returns the number of rows.
fn write_index(args: &Args, out: &Path, global: &GlobalArgs) -> anyhow::Result<usize> {
    let dir = &args.run;
    let batch = BatchFile::load(dir)?;
    let out_dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut rows = Vec::new();
    // One row per video: a chunked video's row is its merge.
    for job in batch.jobs.iter().filter(|j| j.is_video()) {
        let name = &job.video.name;
        let run = dir.join(name);
        let st = JobState::load(dir, name);
        let state = st.as_ref().map_or(State::Pending, |s| s.state);
        let mut row = IndexRow {
            name: name.clone(),
            status: state.word().to_string(),
            detail: st
                .as_ref()
                .and_then(|s| s.error.clone())
                .unwrap_or_else(|| job.video.input.display().to_string()),
            seconds: st.as_ref().and_then(|s| s.seconds),
            ..Default::default()
        };
        if let Ok(text) = std::fs::read_to_string(run.join("summary.json")) {
            if let Ok(s) = serde_json::from_str::<serde_json::Value>(&text) {
                row.frames_kept = s.get("num_images").and_then(|v| v.as_u64());
                row.frames_registered = s.get("num_registered_images").and_then(|v| v.as_u64());
                row.segments = s
                    .get("segments")
                    .and_then(|v| v.as_array())
                    .map(|a| a.len());
            }
        }
        let page = run.join("report.html");
        if !page.is_file() && state == State::Done && run.is_dir() {
            let input = (!args.no_thumbnails).then_some(job.video.input.as_path());
            let options = page_options(args, global);
            if let Err(e) = write_page_with(&run, &page, options, input) {
                tracing::warn!("{name}: no page: {e:#}");
            }
        }
        if page.is_file() {
            row.report = Some(relative_link(out_dir, &page));
        }
        rows.push(row);
    }
    let title = format!(
        "endosfm batch: {}",
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| dir.display().to_string())
    );
    let html = report_page::build_index_page(&title, &dir.display().to_string(), &rows);
    report_page::write_html(out, &html)?;
    Ok(rows.len())
}

/// `target` as a link from a page in `from`: relative when `target` lies below `from`, else a
/// file:// address of the absolute path.
fn relative_link(from: &Path, target: &Path) -> String {
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let (from, target) = (abs(from), abs(target));
    let path = match target.strip_prefix(&from) {
        Ok(rel) => rel.to_string_lossy().into_owned(),
        Err(_) => format!("file://{}", target.display()),
    };
    path.split('/')
        .map(percent_encode)
        .collect::<Vec<_>>()
        .join("/")
        .replacen("file%3A", "file:", 1)
}

fn percent_encode(s: &str) -> String {
    let mut out = String::new();
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}
