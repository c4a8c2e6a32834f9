//! The run page (`endosfm view`): one self-contained HTML file with the sparse models' points and
//! camera paths (a canvas renderer written for this page, no external script), the video's
//! timeline from frames.csv (every decoded frame: registered in which segment, kept but not
//! registered, dropped and why) and the per-stage times and mapper statistics from summary.json.
//! Optionally: thumbnails of the frames (decoded by the caller, at most [`MAX_THUMBNAILS`], the
//! nearest shown on hover), and references (ground truth, a COLMAP run) aligned onto each segment
//! by the Sim3 of `endosfm eval gt` / `endosfm compare`: their trajectories drawn beside ours and
//! the errors per frame as figures ([`crate::figures`], PNG embedded). [`build_index_page`]
//! writes the index page of a batch folder.
//!
//! The data travel as one JSON block (`<script type="application/json" id="run-data">`) with
//! numbers rounded to 3 decimals. Each segment is its own model with its own gauge (segments are
//! not registered to each other), so every segment is normalised into a display frame of its own
//! (centred, scaled to a unit radius, its trajectory's main direction along x, the cameras' up
//! along y) and the segments are laid side by side along x in frame order.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use endosfm_colmap::Reconstruction;
use endosfm_geometry::Rigid3;
use image::RgbImage;
use nalgebra::{Matrix3, Vector2, Vector3};

use crate::align::AlignOptions;
use crate::compare::{load_segments, Segment};
use crate::figures::{self, Series, Style, Trajectory3};
use crate::trajectory::{trajectory_errors, PosePair, TrajectoryErrors};
use crate::EvalError;

/// The page's JavaScript renderer and style (written for this page; no third-party code).
const SCRIPT: &str = include_str!("report_page.js");
const STYLE: &str = include_str!("report_page.css");

/// Points drawn when the page opens by default; more are decimated deterministically.
pub const DEFAULT_MAX_POINTS: usize = 200_000;
/// Points embedded in all by default: those beyond the display budget travel in a second data
/// block that the page parses only when asked ("all points").
pub const DEFAULT_MAX_EMBEDDED_POINTS: usize = 1_000_000;
/// Thumbnails in a page at most (decimated uniformly over the decoded frames).
pub const MAX_THUMBNAILS: usize = 300;
/// A thumbnail's longer side in pixels at most.
pub const THUMBNAIL_SIDE: u32 = 96;

/// A trajectory to draw beside ours: ground truth (one model) or another run's segments.
#[derive(Debug, Clone)]
pub struct Reference {
    /// As the page names it ("ground truth", "COLMAP").
    pub label: String,
    pub segments: Vec<Segment>,
}

/// What to put on the page.
#[derive(Debug, Clone)]
pub struct PageOptions {
    /// At most this many points are drawn when the page opens (a deterministic uniform subset).
    pub max_points: usize,
    /// At most this many points are embedded (the rest of the subset loads on demand).
    pub max_embedded_points: usize,
    /// Frames by decoded frame index (any size: shrunk to [`THUMBNAIL_SIDE`]); see
    /// [`thumbnail_frames`] for which to decode.
    pub thumbnails: Vec<(u64, RgbImage)>,
    pub references: Vec<Reference>,
    /// The alignment onto the references (as `endosfm eval gt` / `endosfm compare` run it).
    pub align: AlignOptions,
}

impl Default for PageOptions {
    fn default() -> Self {
        PageOptions {
            max_points: DEFAULT_MAX_POINTS,
            max_embedded_points: DEFAULT_MAX_EMBEDDED_POINTS,
            thumbnails: Vec::new(),
            references: Vec::new(),
            align: AlignOptions::default(),
        }
    }
}

/// The frames worth a thumbnail among `frames` (decoded frame indices, in decode order): at most
/// `max`, evenly spaced, the first and the last included.
pub fn thumbnail_frames(frames: &[u64], max: usize) -> std::collections::BTreeSet<u64> {
    let n = frames.len();
    if n <= max {
        return frames.iter().copied().collect();
    }
    if max == 0 {
        return Default::default();
    }
    if max == 1 {
        return std::iter::once(frames[0]).collect();
    }
    (0..max)
        .map(|k| frames[(k * (n - 1) + (max - 1) / 2) / (max - 1)])
        .collect()
}

/// The decoded frame indices listed in RUN/frames.csv (empty without one).
pub fn decoded_frames(run: &Path) -> Result<Vec<u64>, EvalError> {
    let path = run.join("frames.csv");
    if !path.is_file() {
        return Ok(Vec::new());
    }
    Ok(read_frames_csv(&path)?.iter().map(|r| r.index).collect())
}

/// What a written page holds (for the caller's message and for tests).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PageInfo {
    /// Segments (models under RUN/sparse/).
    pub segments: usize,
    /// Points in all models.
    pub total_points: usize,
    /// Points embedded in the page.
    pub shown_points: usize,
    /// Timeline entries (rows of frames.csv: one per decoded frame).
    pub timeline_entries: usize,
    /// Thumbnails embedded.
    pub thumbnails: usize,
    /// Reference trajectories drawn (one per segment aligned to a reference).
    pub reference_paths: usize,
    /// The page's size in bytes.
    pub bytes: usize,
}

/// One row of frames.csv, as far as the page needs it.
#[derive(Debug, Clone, PartialEq)]
struct FrameRow {
    index: u64,
    timestamp_s: f64,
    reason: String,
    sharpness: f64,
    sharpness_threshold: f64,
    mean: f64,
    saturated_fraction: f64,
    motion: Option<f64>,
    /// The mapper's columns (when frames.csv has them): keyframe / localised /
    /// dropped-by-selection / unregistered, the segment, inliers, reprojection error.
    status: Option<String>,
    segment: Option<i64>,
    inliers: Option<f64>,
    reproj_error_px: Option<f64>,
}

/// Segment colours (distinct on a dark background, one per segment, cycling).
const PALETTE: [&str; 10] = [
    "#4e9cff", "#ff9f40", "#4cd07d", "#ff5c7a", "#b38cff", "#f2d04b", "#3fd6d6", "#ff7fd1",
    "#a8d85a", "#d0a070",
];

/// Builds the page of the run folder `run` (RUN/sparse/N, RUN/frames.csv, RUN/summary.json;
/// each may be missing, the page then says so).
pub fn build_page(run: &Path, options: &PageOptions) -> Result<(String, PageInfo), EvalError> {
    if !run.is_dir() {
        return Err(EvalError::NotFound(run.to_path_buf()));
    }
    let segments = match load_segments(run) {
        Ok(s) => s,
        Err(EvalError::NoModel(_)) => Vec::new(),
        Err(e) => return Err(e),
    };
    let frames_path = run.join("frames.csv");
    let frames = if frames_path.is_file() {
        Some(read_frames_csv(&frames_path)?)
    } else {
        None
    };
    let summary_path = run.join("summary.json");
    let summary: Option<serde_json::Value> = match std::fs::read_to_string(&summary_path) {
        Ok(text) => Some(serde_json::from_str(&text).map_err(|e| {
            EvalError::Invalid(format!("{}: not JSON: {e}", summary_path.display()))
        })?),
        Err(_) => None,
    };
    let frame_of_name = frame_indices(run, frames.as_deref());

    let data = PageData::collect(&segments, frames.as_deref(), &frame_of_name, options);
    let json = script_json(&data.to_json(run))?;
    let more_json = script_json(&data.more_points_json())?;

    let title = format!(
        "endosfm run: {}",
        run.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| run.display().to_string())
    );
    let mut html = String::with_capacity(json.len() + SCRIPT.len() + 16_384);
    html.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    let _ = writeln!(html, "<title>{}</title>", escape(&title));
    let _ = writeln!(html, "<style>\n{STYLE}</style>\n</head>\n<body>");
    // Errors are recorded in the DOM before anything else runs (the headless test reads them).
    html.push_str(
        "<script>window.addEventListener('error',function(e){var b=document.body;\
         b.dataset.errors=(b.dataset.errors?b.dataset.errors+' | ':'')+e.message;});</script>\n",
    );
    let _ = writeln!(html, "<h1>{}</h1>", escape(&title));
    let _ = writeln!(
        html,
        "<p class=\"sub\">{}</p>",
        escape(&run.display().to_string())
    );

    model_section(&mut html, &data, segments.len(), options);
    timeline_section(&mut html, &data, frames.as_deref());
    stats_section(
        &mut html,
        summary.as_ref(),
        frames.as_ref().map(|f| f.len()),
    );
    references_section(&mut html, &data);
    data_blocks(&mut html, &json, &more_json);

    let info = PageInfo {
        segments: segments.len(),
        total_points: data.total_points,
        shown_points: data.shown_points,
        timeline_entries: frames.as_ref().map_or(0, |f| f.len()),
        thumbnails: data.thumbs.len(),
        reference_paths: data.references.iter().map(|r| r.paths.len()).sum(),
        bytes: html.len(),
    };
    Ok((html, info))
}

/// The model section: what is drawn, the references' legend, the controls and the canvas.
fn model_section(html: &mut String, data: &PageData, num_segments: usize, options: &PageOptions) {
    html.push_str("<section id=\"model\">\n<h2>Sparse model</h2>\n");
    let _ = writeln!(
        html,
        "<p class=\"note\">{} segment(s), {} points; {}. Each segment is its own model (segments \
         are not registered to each other): each is centred, scaled to unit radius and placed \
         beside the previous one. Drag to rotate, shift-drag or right-drag to pan, wheel to \
         zoom, click a point for its track length and reprojection error.</p>",
        num_segments,
        data.total_points,
        if data.shown_points < data.total_points {
            format!(
                "{} shown (a deterministic uniform subset: the display budget is {} points; \
                 {} more embedded, drawn with the button \u{201c}all points\u{201d})",
                data.shown_points,
                options.max_points,
                data.more.len()
            )
        } else {
            "all shown".to_string()
        }
    );
    if !data.references.is_empty() {
        let _ = writeln!(
            html,
            "<p class=\"note\">Dashed: {}, aligned onto each segment by the Sim3 of `endosfm \
             eval gt` / `endosfm compare` (camera centres, robust; orientation from the inlier \
             frames) and drawn in that segment's display frame.</p>",
            escape(
                &data
                    .references
                    .iter()
                    .map(|r| format!("{} ({})", r.label, r.color))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        );
    }
    html.push_str(
        "<div class=\"controls\"><label><input type=\"checkbox\" id=\"show-points\" checked> points</label>\
         <label><input type=\"checkbox\" id=\"show-cams\" checked> cameras</label>\
         <label><input type=\"checkbox\" id=\"seg-colors\"> colour by segment</label>\
         <label><input type=\"checkbox\" id=\"show-refs\" checked> references</label>\
         <label>point size <input type=\"range\" id=\"point-size\" min=\"1\" max=\"5\" value=\"2\"></label>\
         <button id=\"all-points\">all points</button>\
         <button id=\"reset-view\">reset view</button></div>\n\
         <div id=\"view-wrap\"><canvas id=\"view\"></canvas><div id=\"pick\"></div></div>\n\
         <div id=\"seg-legend\" class=\"legend\"></div>\n</section>\n",
    );
}

/// The timeline section: one cell per decoded frame of frames.csv.
fn timeline_section(html: &mut String, data: &PageData, frames: Option<&[FrameRow]>) {
    html.push_str("<section id=\"timeline-section\">\n<h2>Video timeline</h2>\n");
    match frames {
        Some(rows) => {
            let _ = writeln!(
                html,
                "<p class=\"note\">One cell per decoded frame ({} in frames.csv), in decode order; \
                 hover for the frame's decision and measurements{}, click a registered frame to \
                 mark its camera.</p>",
                rows.len(),
                if data.thumbs.is_empty() {
                    String::new()
                } else {
                    format!(
                        " and the nearest of {} thumbnails (about one per {} frames)",
                        data.thumbs.len(),
                        (rows.len() as f64 / data.thumbs.len() as f64).round().max(1.0)
                    )
                }
            );
        }
        None => {
            html.push_str("<p class=\"note\">No frames.csv in this run folder.</p>\n");
        }
    }
    html.push_str(
        "<div id=\"timeline-wrap\"><canvas id=\"timeline\"></canvas><div id=\"tip\"></div></div>\n\
         <div id=\"timeline-legend\" class=\"legend\"></div>\n</section>\n",
    );
}

/// The stage times and mapper statistics of summary.json.
fn stats_section(
    html: &mut String,
    summary: Option<&serde_json::Value>,
    num_frames: Option<usize>,
) {
    html.push_str("<section id=\"stats\">\n<h2>Stages and mapper statistics</h2>\n");
    match summary {
        Some(s) => {
            html.push_str(&summary_tables(s, num_frames));
            if let Some(fig) = stage_figure(s) {
                html.push_str(&figure_html("fig-stages", &fig));
            }
        }
        None => html.push_str("<p class=\"note\">No summary.json in this run folder.</p>\n"),
    }
    html.push_str("</section>\n");
}

/// The tables and figures against the references, when there are any.
fn references_section(html: &mut String, data: &PageData) {
    if !data.references.is_empty() {
        html.push_str("<section id=\"references\">\n<h2>Against the references</h2>\n");
        html.push_str(&reference_tables(&data.references));
        for (k, r) in data.references.iter().enumerate() {
            for (j, fig) in reference_figures(r).iter().enumerate() {
                html.push_str(&figure_html(&format!("fig-ref{k}-{j}"), fig));
            }
        }
        html.push_str("</section>\n");
    }
}

/// The data blocks and the renderer.
fn data_blocks(html: &mut String, json: &str, more_json: &str) {
    html.push_str("<script type=\"application/json\" id=\"run-data\">");
    html.push_str(json);
    html.push_str("</script>\n");
    // Parsed only on demand ("all points").
    html.push_str("<script type=\"application/json\" id=\"run-data-more\">");
    html.push_str(more_json);
    html.push_str("</script>\n<script>\n");
    html.push_str(SCRIPT);
    html.push_str("</script>\n</body>\n</html>\n");
}

/// Writes the page of `run` to `out` (through a temporary file and a rename).
pub fn write_page(run: &Path, out: &Path, options: &PageOptions) -> Result<PageInfo, EvalError> {
    let (html, info) = build_page(run, options)?;
    write_html(out, &html)?;
    Ok(info)
}

/// One video of a batch on its index page.
#[derive(Debug, Clone, Default)]
pub struct IndexRow {
    pub name: String,
    /// pending / running / done / failed.
    pub status: String,
    /// The error, or where it ran.
    pub detail: String,
    pub frames_kept: Option<u64>,
    pub frames_registered: Option<u64>,
    pub segments: Option<usize>,
    pub seconds: Option<f64>,
    /// The video's page, relative to the index page.
    pub report: Option<String>,
}

/// The index page of a batch folder: one row per video.
pub fn build_index_page(title: &str, folder: &str, rows: &[IndexRow]) -> String {
    let mut h = String::with_capacity(4096 + rows.len() * 256);
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    let _ = writeln!(h, "<title>{}</title>", escape(title));
    let _ = writeln!(h, "<style>\n{STYLE}</style>\n</head>\n<body>");
    let _ = writeln!(h, "<h1>{}</h1>", escape(title));
    let _ = writeln!(h, "<p class=\"sub\">{}</p>", escape(folder));
    let count = |w: &str| rows.iter().filter(|r| r.status == w).count();
    let _ = writeln!(
        h,
        "<p class=\"note\">{} videos: {} done, {} failed, {} running, {} pending.</p>",
        rows.len(),
        count("done"),
        count("failed"),
        count("running"),
        count("pending")
    );
    h.push_str("<table id=\"batch-table\"><thead><tr><th>video</th><th>status</th><th>frames registered</th><th>segments</th><th>time (s)</th><th>page</th><th>detail</th></tr></thead><tbody>\n");
    for r in rows {
        let registered = match (r.frames_registered, r.frames_kept) {
            (Some(reg), Some(kept)) if kept > 0 => {
                format!(
                    "{reg} of {kept} ({:.1} %)",
                    100.0 * reg as f64 / kept as f64
                )
            }
            (Some(reg), _) => reg.to_string(),
            _ => "–".into(),
        };
        let link = r.report.as_ref().map_or("–".to_string(), |href| {
            format!("<a class=\"report\" href=\"{}\">report</a>", escape(href))
        });
        let _ = writeln!(
            h,
            "<tr class=\"job {}\" data-name=\"{}\"><td>{}</td><td>{}</td><td>{registered}</td><td>{}</td><td>{}</td><td>{link}</td><td>{}</td></tr>",
            escape(&r.status),
            escape(&r.name),
            escape(&r.name),
            escape(&r.status),
            r.segments.map_or("–".into(), |n| n.to_string()),
            r.seconds.map_or("–".into(), |t| format!("{t:.1}")),
            escape(&r.detail),
        );
    }
    h.push_str("</tbody></table>\n");
    h.push_str("<script>document.body.dataset.rows=String(document.querySelectorAll('#batch-table tbody tr').length);document.body.dataset.ready='1';</script>\n</body>\n</html>\n");
    h
}

/// Writes `html` to `out` through a temporary file and a rename.
pub fn write_html(out: &Path, html: &str) -> Result<(), EvalError> {
    let mut tmp = out.as_os_str().to_owned();
    tmp.push(format!(".tmp-{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, html.as_bytes())
        .map_err(|e| EvalError::Invalid(format!("writing {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, out)
        .map_err(|e| EvalError::Invalid(format!("writing {}: {e}", out.display())))
}

/// Reads frames.csv (columns found by name in the header, so added columns do not break it).
fn read_frames_csv(path: &Path) -> Result<Vec<FrameRow>, EvalError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| EvalError::Invalid(format!("reading {}: {e}", path.display())))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| h.trim() == name);
    let (Some(i_index), Some(i_reason)) = (col("index"), col("reason")) else {
        return Err(EvalError::Invalid(format!(
            "{}: header has no 'index' and 'reason' columns",
            path.display()
        )));
    };
    let (i_t, i_sh, i_thr, i_mean, i_sat, i_mot) = (
        col("timestamp_s"),
        col("sharpness"),
        col("sharpness_threshold"),
        col("mean"),
        col("saturated_fraction"),
        col("motion"),
    );
    let (i_status, i_seg, i_inl, i_rep) = (
        col("status"),
        col("segment"),
        col("inliers"),
        col("reproj_error_px"),
    );
    let mut rows = Vec::new();
    for (k, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: Option<usize>| -> Option<f64> { f.get(i?)?.trim().parse::<f64>().ok() };
        let index = f
            .get(i_index)
            .and_then(|s| s.trim().parse::<u64>().ok())
            .ok_or_else(|| {
                EvalError::Invalid(format!(
                    "{}: line {}: no frame index in '{line}'",
                    path.display(),
                    k + 2
                ))
            })?;
        rows.push(FrameRow {
            index,
            timestamp_s: num(i_t).unwrap_or(f64::NAN),
            reason: f.get(i_reason).map_or("kept", |s| s.trim()).to_string(),
            sharpness: num(i_sh).unwrap_or(f64::NAN),
            sharpness_threshold: num(i_thr).unwrap_or(f64::NAN),
            mean: num(i_mean).unwrap_or(f64::NAN),
            saturated_fraction: num(i_sat).unwrap_or(f64::NAN),
            motion: num(i_mot),
            status: i_status
                .and_then(|i| f.get(i))
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty()),
            segment: i_seg
                .and_then(|i| f.get(i))
                .and_then(|s| s.trim().parse::<i64>().ok()),
            inliers: num(i_inl),
            reproj_error_px: num(i_rep),
        });
    }
    Ok(rows)
}

/// Image name -> decoded frame index. The database lists the kept frames in decode order (the
/// extractor inserts them so), which names image folders' frames too; without a usable database,
/// video frames' names (`frame_NNNNNN.png`) carry the index.
fn frame_indices(run: &Path, frames: Option<&[FrameRow]>) -> HashMap<String, u64> {
    let mut map = HashMap::new();
    if let Some(rows) = frames {
        let kept: Vec<u64> = rows
            .iter()
            .filter(|r| r.reason == "kept")
            .map(|r| r.index)
            .collect();
        let db_path = run.join("database.db");
        if db_path.is_file() {
            if let Ok(images) =
                endosfm_colmap::Database::open_read_only(&db_path).and_then(|db| db.images())
            {
                if images.len() == kept.len() {
                    for (image, index) in images.into_iter().zip(kept) {
                        map.insert(image.name, index);
                    }
                    return map;
                }
            }
        }
    }
    map
}

/// The index in `frame_000123.png`-style names.
fn index_in_name(name: &str) -> Option<u64> {
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    let digits: String = stem
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// splitmix64: the deterministic hash behind the display subset.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn r3(x: f64) -> f64 {
    if x.is_finite() {
        let r = (x * 1000.0).round() / 1000.0;
        if r == 0.0 {
            0.0
        } else {
            r
        }
    } else {
        0.0
    }
}

/// One camera of a segment's path, in display coordinates.
struct PathCamera {
    center: Vector3<f64>,
    /// Image corners at the frustum's depth (top-left, top-right, bottom-right, bottom-left).
    corners: [Vector3<f64>; 4],
    frame: Option<u64>,
    name: String,
}

struct SegmentData {
    label: String,
    color: &'static str,
    num_points: usize,
    cameras: Vec<PathCamera>,
}

/// Points in display coordinates, as the script reads them.
#[derive(Default)]
struct PointsBlock {
    xyz: Vec<f64>,
    rgb: Vec<u32>,
    seg: Vec<usize>,
    track: Vec<usize>,
    err: Vec<f64>,
    ids: Vec<u64>,
}

impl PointsBlock {
    fn of(segments: &[Segment], display: &[DisplayFrame], which: &[(usize, u64)]) -> PointsBlock {
        let mut b = PointsBlock {
            xyz: Vec::with_capacity(which.len() * 3),
            ..Default::default()
        };
        for &(k, id) in which {
            let p = &segments[k].model.points3d()[&id];
            let v = display[k].apply(&p.xyz);
            b.xyz.extend([r3(v.x), r3(v.y), r3(v.z)]);
            let [r, g, bl] = p.color;
            b.rgb
                .push((u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(bl));
            b.seg.push(k);
            b.track.push(p.track.len());
            b.err.push(r3(p.error));
            b.ids.push(id);
        }
        b
    }

    fn len(&self) -> usize {
        self.ids.len()
    }

    fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "xyz": self.xyz,
            "rgb": self.rgb,
            "seg": self.seg,
            "track": self.track,
            "err": self.err,
            "id": self.ids,
        })
    }
}

/// One of our segments aligned onto a reference.
struct RefSegment {
    /// Our segment (index) and the reference segment's label.
    segment: usize,
    reference_segment: String,
    /// Decoded frame index (else position) of each shared frame, in frame order.
    frames_x: Vec<f64>,
    errors: TrajectoryErrors,
    /// Our camera centres under the alignment (reference frame) and the reference's.
    ours_aligned: Vec<Vector3<f64>>,
    reference_centres: Vec<Vector3<f64>>,
}

/// A reference as the page draws it.
struct RefData {
    label: String,
    color: &'static str,
    figure_color: figures::Color,
    /// Per aligned segment: the reference's centres in that segment's display frame.
    paths: Vec<(usize, Vec<Vector3<f64>>)>,
    segments: Vec<RefSegment>,
    segment_labels: Vec<String>,
}

/// Reference colours on the page (dark background) and in the figures (white background).
const REF_COLORS: [(&str, figures::Color); 3] = [
    ("#f4f4f4", figures::PALETTE[0]),
    ("#ff4fd8", [200, 30, 170]),
    ("#7dffb0", [20, 150, 80]),
];

/// Everything the script draws.
struct PageData {
    total_points: usize,
    shown_points: usize,
    points: PointsBlock,
    /// Embedded beyond the display budget, parsed on demand.
    more: PointsBlock,
    segments: Vec<SegmentData>,
    frames: Vec<FrameRow>,
    frame_segment: Vec<i64>,
    /// (decoded frame index, base64 JPEG), by frame index.
    thumbs: Vec<(u64, String)>,
    references: Vec<RefData>,
}

/// A segment's display frame: display = rotation * (x - center) / scale + offset.
struct DisplayFrame {
    center: Vector3<f64>,
    scale: f64,
    rotation: Matrix3<f64>,
    offset: Vector3<f64>,
}

impl DisplayFrame {
    fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * (x - self.center) / self.scale + self.offset
    }

    /// Centred on the points' median, unit radius at their 90th percentile distance, the camera
    /// path's main direction along +x and the cameras' mean up (-y in COLMAP's camera frame)
    /// along +y.
    fn of(model: &Reconstruction, path: &[(Vector3<f64>, Matrix3<f64>)]) -> DisplayFrame {
        let mut pts: Vec<Vector3<f64>> = model.points3d().values().map(|p| p.xyz).collect();
        pts.extend(path.iter().map(|(c, _)| *c));
        if pts.is_empty() {
            return DisplayFrame {
                center: Vector3::zeros(),
                scale: 1.0,
                rotation: Matrix3::identity(),
                offset: Vector3::zeros(),
            };
        }
        let median = |k: usize| {
            let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let center = Vector3::new(median(0), median(1), median(2));
        let mut d: Vec<f64> = pts.iter().map(|p| (p - center).norm()).collect();
        d.sort_by(f64::total_cmp);
        let scale = d[(d.len() * 9 / 10).min(d.len() - 1)];
        let scale = if scale.is_finite() && scale > 0.0 {
            scale
        } else {
            1.0
        };
        // Main direction of the camera path (first to last camera; the points' when too short).
        let mut along = match (path.first(), path.last()) {
            (Some(a), Some(b)) if (b.0 - a.0).norm() > 1e-9 * scale => b.0 - a.0,
            _ => Vector3::x(),
        };
        along.normalize_mut();
        // World up: minus the mean of the cameras' y axes in world coordinates (rows of R).
        let mut up = path
            .iter()
            .fold(Vector3::zeros(), |acc, (_, r)| acc - r.row(1).transpose());
        up -= along * along.dot(&up);
        if up.norm() < 1e-9 {
            up = if along.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            up -= along * along.dot(&up);
        }
        up.normalize_mut();
        let side = along.cross(&up);
        let rotation = Matrix3::from_rows(&[along.transpose(), up.transpose(), side.transpose()]);
        DisplayFrame {
            center,
            scale,
            rotation,
            offset: Vector3::zeros(),
        }
    }
}

impl PageData {
    fn collect(
        segments: &[Segment],
        frames: Option<&[FrameRow]>,
        frame_of_name: &HashMap<String, u64>,
        options: &PageOptions,
    ) -> PageData {
        let frame_of = |name: &str| {
            frame_of_name
                .get(name)
                .copied()
                .or_else(|| index_in_name(name))
        };
        let (total_points, all, more) = point_subsets(segments, options);
        let mut data = PageData {
            total_points,
            shown_points: all.len(),
            points: PointsBlock::default(),
            more: PointsBlock::default(),
            segments: Vec::new(),
            frames: frames.map(<[FrameRow]>::to_vec).unwrap_or_default(),
            frame_segment: Vec::new(),
            thumbs: thumbnails(&options.thumbnails),
            references: Vec::new(),
        };
        let mut registered: BTreeMap<u64, usize> = BTreeMap::new();
        let mut display = Vec::new();
        let mut x_next = 0.0;
        for (k, s) in segments.iter().enumerate() {
            let (segment, frame) = segment_display(k, s, &frame_of, &mut x_next, &mut registered);
            data.segments.push(segment);
            display.push(frame);
        }
        data.points = PointsBlock::of(segments, &display, &all);
        data.more = PointsBlock::of(segments, &display, &more);
        data.frame_segment = frame_segments(&data.frames, &registered, segments.len());
        for (r, reference) in options.references.iter().enumerate() {
            data.references.push(reference_data(
                r, reference, segments, &display, &frame_of, options,
            ));
        }
        data
    }

    fn more_points_json(&self) -> serde_json::Value {
        self.more.to_json()
    }

    fn to_json(&self, run: &Path) -> serde_json::Value {
        use serde_json::json;
        let segments: Vec<serde_json::Value> = self
            .segments
            .iter()
            .map(|s| {
                let flat = |v: &Vector3<f64>| [r3(v.x), r3(v.y), r3(v.z)];
                let centers: Vec<f64> = s.cameras.iter().flat_map(|c| flat(&c.center)).collect();
                let corners: Vec<f64> = s
                    .cameras
                    .iter()
                    .flat_map(|c| c.corners.iter().flat_map(flat).collect::<Vec<_>>())
                    .collect();
                let frames: Vec<i64> = s
                    .cameras
                    .iter()
                    .map(|c| c.frame.map_or(-1, |f| f as i64))
                    .collect();
                let names: Vec<&str> = s.cameras.iter().map(|c| c.name.as_str()).collect();
                json!({
                    "label": s.label,
                    "color": s.color,
                    "num_points": s.num_points,
                    "centers": centers,
                    "corners": corners,
                    "frames": frames,
                    "names": names,
                })
            })
            .collect();
        let reasons: Vec<&str> = {
            let mut r: Vec<&str> = self.frames.iter().map(|f| f.reason.as_str()).collect();
            r.sort_unstable();
            r.dedup();
            r
        };
        let reason_code: HashMap<&str, usize> =
            reasons.iter().enumerate().map(|(i, r)| (*r, i)).collect();
        let statuses: Vec<&str> = {
            let mut r: Vec<&str> = self
                .frames
                .iter()
                .filter_map(|f| f.status.as_deref())
                .collect();
            r.sort_unstable();
            r.dedup();
            r
        };
        let status_code: HashMap<&str, usize> =
            statuses.iter().enumerate().map(|(i, r)| (*r, i)).collect();
        let rd = |x: f64| r3(x);
        json!({
            "run": run.display().to_string(),
            "total_points": self.total_points,
            "shown_points": self.shown_points,
            "more_points": self.more.len(),
            "points": self.points.to_json(),
            "segments": segments,
            "thumbs": {
                "frame": self.thumbs.iter().map(|t| t.0).collect::<Vec<_>>(),
                "jpeg": self.thumbs.iter().map(|t| t.1.as_str()).collect::<Vec<_>>(),
            },
            "references": self.references.iter().map(|r| json!({
                "label": r.label,
                "color": r.color,
                "paths": r.paths.iter().map(|(k, p)| json!({
                    "segment": k,
                    "xyz": p.iter().flat_map(|v| [r3(v.x), r3(v.y), r3(v.z)]).collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
            "timeline": {
                "reasons": reasons,
                "index": self.frames.iter().map(|f| f.index).collect::<Vec<_>>(),
                "t": self.frames.iter().map(|f| rd(f.timestamp_s)).collect::<Vec<_>>(),
                "reason": self.frames.iter().map(|f| reason_code[f.reason.as_str()]).collect::<Vec<_>>(),
                "segment": self.frame_segment,
                "sharpness": self.frames.iter().map(|f| rd(f.sharpness)).collect::<Vec<_>>(),
                "threshold": self.frames.iter().map(|f| rd(f.sharpness_threshold)).collect::<Vec<_>>(),
                "mean": self.frames.iter().map(|f| rd(f.mean)).collect::<Vec<_>>(),
                "saturated": self.frames.iter().map(|f| rd(f.saturated_fraction)).collect::<Vec<_>>(),
                "motion": self.frames.iter().map(|f| f.motion.map(rd)).collect::<Vec<_>>(),
                "statuses": statuses,
                "status": self.frames.iter().map(|f| f.status.as_deref().map_or(-1, |s| status_code[s] as i64)).collect::<Vec<_>>(),
                "inliers": self.frames.iter().map(|f| f.inliers.map(rd)).collect::<Vec<_>>(),
                "reproj": self.frames.iter().map(|f| f.reproj_error_px.map(rd)).collect::<Vec<_>>(),
            },
        })
    }
}

/// The points to embed, as (segment, point id) in that order: the display subset (the
/// `max_points` smallest hashes of (segment, point id)) and the rest of the `max_embedded_points`
/// smallest, loaded on demand; with the number of points in all.
fn point_subsets(
    segments: &[Segment],
    options: &PageOptions,
) -> (usize, Vec<(usize, u64)>, Vec<(usize, u64)>) {
    let mut all: Vec<(u64, usize, u64)> = Vec::new();
    for (k, s) in segments.iter().enumerate() {
        for &id in s.model.points3d().keys() {
            all.push((splitmix64(((k as u64) << 48) ^ id), k, id));
        }
    }
    let total_points = all.len();
    let embedded = options.max_embedded_points.max(options.max_points);
    if all.len() > embedded {
        all.select_nth_unstable(embedded);
        all.truncate(embedded);
    }
    // The display subset: the smallest hashes; the rest of the embedded ones on demand.
    let mut more: Vec<(u64, usize, u64)> = if all.len() > options.max_points {
        all.select_nth_unstable(options.max_points);
        all.split_off(options.max_points)
    } else {
        Vec::new()
    };
    all.sort_by_key(|&(_, k, id)| (k, id));
    more.sort_by_key(|&(_, k, id)| (k, id));
    let ids = |v: &[(u64, usize, u64)]| v.iter().map(|&(_, k, id)| (k, id)).collect::<Vec<_>>();
    (total_points, ids(&all), ids(&more))
}

/// Segment `k`'s camera path and display frame, placed at `x_next` (advanced past it); its
/// registered frames go into `registered` (decoded frame index -> segment).
fn segment_display(
    k: usize,
    s: &Segment,
    frame_of: &dyn Fn(&str) -> Option<u64>,
    x_next: &mut f64,
    registered: &mut BTreeMap<u64, usize>,
) -> (SegmentData, DisplayFrame) {
    // The camera path in frame order (by decoded frame index, else by name).
    let mut cams: Vec<(&str, Option<u64>, Vector3<f64>, Matrix3<f64>, u32)> = s
        .model
        .images()
        .values()
        .filter_map(|im| {
            let pose = im.cam_from_world.as_ref()?;
            let r = pose.rotation.to_rotation_matrix().into_inner();
            Some((
                im.name.as_str(),
                frame_of(&im.name),
                pose.center(),
                r,
                im.camera_id,
            ))
        })
        .collect();
    cams.sort_by(|a, b| (a.1, a.0).cmp(&(b.1, b.0)));
    let path: Vec<(Vector3<f64>, Matrix3<f64>)> = cams.iter().map(|c| (c.2, c.3)).collect();
    let mut frame = DisplayFrame::of(&s.model, &path);
    // Side by side along x: this segment's left edge 0.5 after the previous one's right.
    let xs = s
        .model
        .points3d()
        .values()
        .map(|p| p.xyz)
        .chain(path.iter().map(|c| c.0))
        .map(|p| (frame.rotation * (p - frame.center) / frame.scale).x);
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    let (lo, hi) = if lo.is_finite() {
        (lo.max(-3.0), hi.min(3.0))
    } else {
        (-1.0, 1.0)
    };
    frame.offset = Vector3::new(*x_next - lo, 0.0, 0.0);
    *x_next += hi - lo + 0.5;

    let frustum_depth = 0.06 * frame.scale;
    let cameras = cams
        .iter()
        .map(|&(name, index, c, r, camera_id)| {
            if let Some(i) = index {
                registered.insert(i, k);
            }
            let corners = frustum_corners(&s.model, camera_id);
            let world = |xy: Vector2<f64>| {
                let p_cam = Vector3::new(xy.x, xy.y, 1.0) * frustum_depth;
                frame.apply(&(r.transpose() * p_cam + c))
            };
            PathCamera {
                center: frame.apply(&c),
                corners: corners.map(world),
                frame: index,
                name: name.to_string(),
            }
        })
        .collect();
    let segment = SegmentData {
        label: s.label.clone(),
        color: PALETTE[k % PALETTE.len()],
        num_points: s.model.points3d().len(),
        cameras,
    };
    (segment, frame)
}

/// Per row of frames.csv: the segment that registered it, -1 kept but unregistered, -2 dropped.
fn frame_segments(
    frames: &[FrameRow],
    registered: &BTreeMap<u64, usize>,
    num_segments: usize,
) -> Vec<i64> {
    let nseg = num_segments as i64;
    frames
        .iter()
        .map(|f| {
            if f.reason != "kept" {
                return -2;
            }
            if let Some(&k) = registered.get(&f.index) {
                return k as i64;
            }
            // The mapper's own record, when frames.csv has it and no model says otherwise.
            match (f.status.as_deref(), f.segment) {
                (Some("keyframe" | "localised"), Some(g)) if (0..nseg).contains(&g) => g,
                _ => -1,
            }
        })
        .collect()
}

/// Reference `r` aligned onto every segment it aligns to, its paths in their display frames.
fn reference_data(
    r: usize,
    reference: &Reference,
    segments: &[Segment],
    display: &[DisplayFrame],
    frame_of: &dyn Fn(&str) -> Option<u64>,
    options: &PageOptions,
) -> RefData {
    let (color, figure_color) = REF_COLORS[r % REF_COLORS.len()];
    let mut rd = RefData {
        label: reference.label.clone(),
        color,
        figure_color,
        paths: Vec::new(),
        segments: Vec::new(),
        segment_labels: segments.iter().map(|s| s.label.clone()).collect(),
    };
    for (k, s) in segments.iter().enumerate() {
        let Some(aligned) = align_segment(&s.model, reference, frame_of, &options.align) else {
            continue;
        };
        let inv = aligned.errors.sim3.inverse();
        let path = aligned
            .reference_centres
            .iter()
            .map(|c| display[k].apply(&inv.transform_point(c)))
            .collect();
        rd.paths.push((k, path));
        rd.segments.push(RefSegment {
            segment: k,
            ..aligned
        });
    }
    rd
}

/// The image corners of `camera_id` in normalised camera coordinates (z = 1), clamped for wide
/// fisheyes; a pinhole of the camera's focal length where the model cannot unproject a corner.
fn frustum_corners(model: &Reconstruction, camera_id: u32) -> [Vector2<f64>; 4] {
    let Some(cam) = model.cameras.get(&camera_id) else {
        return [
            Vector2::new(-0.5, -0.4),
            Vector2::new(0.5, -0.4),
            Vector2::new(0.5, 0.4),
            Vector2::new(-0.5, 0.4),
        ];
    };
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (fx, fy) = cam.focal_lengths();
    let (cx, cy) = cam.principal_point();
    [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)].map(|(u, v)| {
        let uv = Vector2::new(u, v);
        let xy = cam
            .cam_from_img(&uv)
            .filter(|xy| xy.x.is_finite() && xy.y.is_finite())
            .unwrap_or_else(|| Vector2::new((u - cx) / fx.max(1e-9), (v - cy) / fy.max(1e-9)));
        Vector2::new(xy.x.clamp(-2.0, 2.0), xy.y.clamp(-2.0, 2.0))
    })
}

/// Our segment `model` aligned onto the reference segment sharing most frames with it; `None`
/// when fewer than two frames are shared or the alignment fails.
fn align_segment(
    model: &Reconstruction,
    reference: &Reference,
    frame_of: &dyn Fn(&str) -> Option<u64>,
    options: &AlignOptions,
) -> Option<RefSegment> {
    let ours: Vec<(&str, Rigid3)> = model
        .images()
        .values()
        .filter_map(|im| Some((im.name.as_str(), im.cam_from_world?)))
        .collect();
    let best = reference.segments.iter().max_by_key(|r| {
        let names: std::collections::HashSet<&str> = r
            .model
            .images()
            .values()
            .filter(|im| im.cam_from_world.is_some())
            .map(|im| im.name.as_str())
            .collect();
        ours.iter().filter(|(n, _)| names.contains(n)).count()
    })?;
    let poses: HashMap<&str, Rigid3> = best
        .model
        .images()
        .values()
        .filter_map(|im| Some((im.name.as_str(), im.cam_from_world?)))
        .collect();
    let mut shared: Vec<(Option<u64>, &str, PosePair)> = ours
        .iter()
        .filter_map(|&(name, estimate)| {
            let reference = *poses.get(name)?;
            Some((
                frame_of(name),
                name,
                PosePair {
                    reference,
                    estimate,
                },
            ))
        })
        .collect();
    shared.sort_by(|a, b| {
        (a.0, a.1)
            .partial_cmp(&(b.0, b.1))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let pairs: Vec<PosePair> = shared.iter().map(|s| s.2).collect();
    let errors = trajectory_errors(&pairs, options)?;
    Some(RefSegment {
        segment: 0,
        reference_segment: best.label.clone(),
        frames_x: shared
            .iter()
            .enumerate()
            .map(|(i, s)| s.0.map_or(i as f64, |f| f as f64))
            .collect(),
        ours_aligned: pairs
            .iter()
            .map(|p| errors.sim3.transform_point(&p.estimate.center()))
            .collect(),
        reference_centres: pairs.iter().map(|p| p.reference.center()).collect(),
        errors,
    })
}

/// The thumbnails as (frame index, base64 JPEG of at most [`THUMBNAIL_SIDE`] pixels), at most
/// [`MAX_THUMBNAILS`] (evenly spaced when given more), by frame index.
fn thumbnails(images: &[(u64, RgbImage)]) -> Vec<(u64, String)> {
    let mut frames: Vec<u64> = images.iter().map(|t| t.0).collect();
    frames.sort_unstable();
    frames.dedup();
    let keep = thumbnail_frames(&frames, MAX_THUMBNAILS);
    let mut out: Vec<(u64, String)> = Vec::new();
    for (frame, img) in images {
        if !keep.contains(frame) || out.iter().any(|t| t.0 == *frame) {
            continue;
        }
        out.push((*frame, base64(&thumbnail_jpeg(img))));
    }
    out.sort_by_key(|t| t.0);
    out
}

/// `img` shrunk to at most [`THUMBNAIL_SIDE`] pixels on its longer side, as a JPEG.
pub fn thumbnail_jpeg(img: &RgbImage) -> Vec<u8> {
    let (w, h) = img.dimensions();
    let s = f64::from(THUMBNAIL_SIDE) / f64::from(w.max(h).max(1));
    let small;
    let img = if s < 1.0 {
        let (tw, th) = (
            ((f64::from(w) * s).round() as u32).max(1),
            ((f64::from(h) * s).round() as u32).max(1),
        );
        small = image::imageops::resize(img, tw, th, image::imageops::FilterType::Triangle);
        &small
    } else {
        img
    };
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 72)
        .encode_image(img)
        .expect("JPEG encoding into memory");
    out
}

/// Standard base64 with padding (RFC 4648).
fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (u32::from(c[0]) << 16)
            | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
            | u32::from(*c.get(2).unwrap_or(&0));
        for k in 0..4 {
            if k <= c.len() {
                out.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// JSON for inside a <script> element: no '<' at all, so neither "</script>" nor "<!--" occurs.
fn script_json(v: &serde_json::Value) -> Result<String, EvalError> {
    Ok(serde_json::to_string(v)
        .map_err(|e| EvalError::Invalid(format!("page data: {e}")))?
        .replace('<', "\\u003c"))
}

fn figure_html(id: &str, fig: &figures::Canvas) -> String {
    format!(
        "<figure><img id=\"{id}\" alt=\"figure\" width=\"{}\" height=\"{}\" src=\"data:image/png;base64,{}\"></figure>\n",
        fig.image.width(),
        fig.image.height(),
        base64(&fig.png())
    )
}

/// Seconds per stage from summary.json (as `reconstruct` writes it), as a bar chart.
fn stage_figure(s: &serde_json::Value) -> Option<figures::Canvas> {
    let stages = s.get("stages")?.as_object()?;
    let (names, secs): (Vec<String>, Vec<f64>) = stages
        .iter()
        .filter_map(|(k, v)| Some((k.strip_suffix("_s")?.to_string(), v.as_f64()?)))
        .unzip();
    if names.is_empty() {
        return None;
    }
    Some(figures::bar_chart(
        "seconds per stage",
        "s",
        &names,
        &[("endosfm".into(), figures::PALETTE[2], secs)],
        640,
        320,
    ))
}

/// Per reference and aligned segment: the alignment and the errors.
fn reference_tables(refs: &[RefData]) -> String {
    let mut h = String::from(
        "<table id=\"reference-table\"><thead><tr><th>reference</th><th>segment</th><th>reference segment</th><th>shared frames</th><th>alignment inliers</th><th>scale</th><th>ATE RMSE</th><th>ATE / path</th><th>RTE</th><th>ROT (deg)</th><th>rotation error median (deg)</th></tr></thead><tbody>\n",
    );
    for r in refs {
        if r.segments.is_empty() {
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td colspan=\"10\">no segment shares two frames with it</td></tr>",
                escape(&r.label)
            );
        }
        for s in &r.segments {
            let e = &s.errors;
            let _ = writeln!(
                h,
                "<tr><td><span class=\"sw\" style=\"background:{}\"></span>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.2} %</td><td>{:.4}</td><td>{:.3}</td><td>{}</td></tr>",
                r.color,
                escape(&r.label),
                escape(&r.segment_labels[s.segment]),
                escape(&s.reference_segment),
                e.frames,
                e.alignment_inliers,
                e.alignment_scale,
                e.ate_rmse,
                100.0 * e.ate_fraction_of_path,
                e.rte_mean,
                e.rot_mean_deg,
                crate::stats::median(&e.rotation_errors_deg)
                    .map_or("–".into(), |m| format!("{m:.3}")),
            );
        }
    }
    h.push_str("</tbody></table>\n");
    h
}

/// The figures of one reference: trajectories, errors per frame, rotation-error CDF.
fn reference_figures(r: &RefData) -> Vec<figures::Canvas> {
    if r.segments.is_empty() {
        return Vec::new();
    }
    let color = |s: &RefSegment| figures::PALETTE[1 + s.segment % (figures::PALETTE.len() - 1)];
    let name = |s: &RefSegment| format!("segment {}", r.segment_labels[s.segment]);
    let mut traj = Vec::new();
    for s in &r.segments {
        traj.push(Trajectory3 {
            label: if traj.is_empty() {
                r.label.clone()
            } else {
                String::new()
            },
            color: r.figure_color,
            points: s.reference_centres.clone(),
        });
    }
    for s in &r.segments {
        traj.push(Trajectory3 {
            label: name(s),
            color: color(s),
            points: s.ours_aligned.clone(),
        });
    }
    let per_frame = |what: &dyn Fn(&TrajectoryErrors) -> &Vec<f64>| -> Vec<Series> {
        r.segments
            .iter()
            .map(|s| Series {
                label: name(s),
                color: color(s),
                style: Style::LineDots,
                points: s
                    .frames_x
                    .iter()
                    .copied()
                    .zip(what(&s.errors).iter().copied())
                    .collect(),
            })
            .collect()
    };
    let cdfs: Vec<Series> = r
        .segments
        .iter()
        .map(|s| Series {
            label: name(s),
            color: color(s),
            style: Style::Line,
            points: figures::cdf(&s.errors.rotation_errors_deg),
        })
        .collect();
    vec![
        figures::trajectory_views(
            &format!(
                "camera centres against {} (Sim3-aligned per segment)",
                r.label
            ),
            &traj,
            1100,
            440,
        ),
        figures::plot(
            &format!("position error per frame against {}", r.label),
            "frame",
            &format!("position error ({} units)", r.label),
            &per_frame(&|e| &e.position_errors),
            640,
            340,
        ),
        figures::plot(
            &format!("rotation error per frame against {}", r.label),
            "frame",
            "rotation error (deg)",
            &per_frame(&|e| &e.rotation_errors_deg),
            640,
            340,
        ),
        figures::plot(
            &format!("rotation error CDF against {}", r.label),
            "rotation error (deg)",
            "fraction of frames",
            &cdfs,
            640,
            340,
        ),
    ]
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn fmt_num(v: Option<&serde_json::Value>, decimals: usize) -> String {
    match v.and_then(serde_json::Value::as_f64) {
        Some(x) => format!("{x:.decimals$}"),
        None => "–".to_string(),
    }
}

/// The stage and mapper tables from summary.json (as `reconstruct` and `map` write it).
fn summary_tables(s: &serde_json::Value, decoded: Option<usize>) -> String {
    let mut h = String::new();
    let counts = FrameCounts::of(s);
    stage_table(&mut h, s, decoded, &counts);
    run_table(&mut h, s, decoded, &counts);
    segment_table(&mut h, s);
    h
}

/// The frame counts of summary.json.
struct FrameCounts {
    /// Database images.
    kept: Option<u64>,
    /// Registered by the mapper.
    mapped: Option<u64>,
    /// Localised afterwards.
    localised: Option<u64>,
    /// Mapped and localised.
    registered: Option<u64>,
}

impl FrameCounts {
    fn of(s: &serde_json::Value) -> Self {
        // After `localise` (reconstruct's last stage) the models hold the mapper's images and the
        // localised ones; the mapper's own counts are those of the images it was given.
        let localise = s.get("localise");
        let count = |v: Option<&serde_json::Value>, k: &str| {
            v.and_then(|v| v.get(k)).and_then(serde_json::Value::as_u64)
        };
        let localised = count(localise, "num_localised")
            .map(|n| n + count(localise, "num_localised_earlier").unwrap_or(0));
        let kept = count(localise, "num_images").or(count(Some(s), "num_images"));
        let mapped = count(Some(s), "num_registered_images");
        let registered = match (mapped, localised) {
            (Some(m), Some(l)) => Some(m + l),
            (m, _) => m,
        };
        FrameCounts {
            kept,
            mapped,
            localised,
            registered,
        }
    }
}

/// The stage table: time, share and throughput per stage.
fn stage_table(
    h: &mut String,
    s: &serde_json::Value,
    decoded: Option<usize>,
    counts: &FrameCounts,
) {
    let (kept, mapped, localised) = (counts.kept, counts.mapped, counts.localised);
    let stages = s.get("stages").and_then(serde_json::Value::as_object);
    h.push_str("<table id=\"stage-table\"><thead><tr><th>stage</th><th>time (s)</th><th>share</th><th>throughput</th></tr></thead><tbody>\n");
    match stages {
        Some(st) => {
            let total: f64 = st.values().filter_map(serde_json::Value::as_f64).sum();
            for (stage, what, count) in [
                ("extract", "decoded frames", decoded.map(|d| d as u64)),
                ("match", "kept frames", kept),
                ("refine", "kept frames", kept),
                ("map", "mapped frames", mapped),
                ("localise", "localised frames", localised),
            ] {
                let Some(t) = st.get(&format!("{stage}_s")).and_then(|v| v.as_f64()) else {
                    continue;
                };
                let thr = match count {
                    Some(n) if t > 0.0 => format!("{:.1} {what}/s", n as f64 / t),
                    _ => "–".into(),
                };
                let _ = writeln!(
                    h,
                    "<tr><td>{stage}</td><td>{t:.2}</td><td>{:.0} %</td><td>{thr}</td></tr>",
                    if total > 0.0 { 100.0 * t / total } else { 0.0 }
                );
            }
            let _ = writeln!(
                h,
                "<tr class=\"total\"><td>total</td><td>{total:.2}</td><td></td><td></td></tr>"
            );
        }
        None => h.push_str(
            "<tr><td colspan=\"4\">no stage times (summary.json of a `map` run, not of `reconstruct`)</td></tr>\n",
        ),
    }
    h.push_str("</tbody></table>\n");
}

/// The run table: frame counts, pairs, the mapper's statistics.
fn run_table(h: &mut String, s: &serde_json::Value, decoded: Option<usize>, counts: &FrameCounts) {
    let (kept, mapped, localised, registered) = (
        counts.kept,
        counts.mapped,
        counts.localised,
        counts.registered,
    );
    // Totals.
    h.push_str("<table id=\"run-table\"><tbody>\n");
    let mut row = |k: &str, v: String| {
        let _ = writeln!(h, "<tr><th>{}</th><td>{}</td></tr>", escape(k), escape(&v));
    };
    if let Some(d) = decoded {
        row("decoded frames (frames.csv)", d.to_string());
    }
    if let Some(k) = kept {
        row("kept frames (database images)", k.to_string());
    }
    if let Some(r) = registered {
        let pct = kept
            .filter(|&k| k > 0)
            .map(|k| format!(" ({:.1} % of kept)", 100.0 * r as f64 / k as f64))
            .unwrap_or_default();
        row("registered frames", format!("{r}{pct}"));
    }
    if let (Some(m), Some(l)) = (mapped, localised) {
        row(
            "of them mapped / localised",
            format!("{m} / {l} (localised frames are posed against the model, their observations added to its tracks)"),
        );
    }
    if let Some(p) = s
        .get("num_verified_pairs")
        .and_then(serde_json::Value::as_u64)
    {
        row("verified pairs", p.to_string());
    }
    if let Some(r) = s.get("empty_reason").and_then(serde_json::Value::as_str) {
        row("no model because", r.to_string());
    }
    if let Some(st) = s.get("stats").and_then(serde_json::Value::as_object) {
        let n = |k: &str| st.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
        row(
            "bundle adjustments",
            format!(
                "{} local ({} iterations), {} global ({} iterations)",
                n("num_local_ba"),
                n("num_local_ba_iterations"),
                n("num_global_ba"),
                n("num_global_ba_iterations")
            ),
        );
        row(
            "registration failures / dropped / merged segments",
            format!(
                "{} / {} / {}",
                n("num_registration_failures"),
                n("num_dropped_segments"),
                n("num_merged_segments")
            ),
        );
        let t = |k: &str| fmt_num(st.get(k), 2);
        row(
            "mapper time (s)",
            format!(
                "total {}: load {}, init {}, register {}, triangulate {}, local BA {}, global BA {}, filter {}, merge {}",
                t("time_total_s"),
                t("time_load_s"),
                t("time_init_s"),
                t("time_register_s"),
                t("time_triangulate_s"),
                t("time_local_ba_s"),
                t("time_global_ba_s"),
                t("time_filter_s"),
                t("time_merge_s")
            ),
        );
    }
    h.push_str("</tbody></table>\n");
}

/// The segment table, as the mapper left them (localised frames are counted in the run table).
fn segment_table(h: &mut String, s: &serde_json::Value) {
    // Segments, as the mapper left them (localised frames are counted above).
    h.push_str("<table id=\"segment-table\"><thead><tr><th>segment</th><th>mapped frames</th><th>first .. last</th><th>points</th><th>observations</th><th>mean track length</th><th>mean reprojection error (px)</th></tr></thead><tbody>\n");
    let segs = s
        .get("segments")
        .and_then(serde_json::Value::as_array)
        .cloned()
        .unwrap_or_default();
    if segs.is_empty() {
        h.push_str("<tr><td colspan=\"7\">no segment</td></tr>\n");
    }
    for (k, g) in segs.iter().enumerate() {
        let get = |key: &str| g.get(key);
        let idx = get("index").and_then(|v| v.as_u64()).unwrap_or(k as u64) as usize;
        let _ = writeln!(
            h,
            "<tr><td><span class=\"sw\" style=\"background:{}\"></span>{idx}</td><td>{}</td><td>{} .. {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            PALETTE[idx % PALETTE.len()],
            fmt_num(get("num_images"), 0),
            escape(get("first_image").and_then(|v| v.as_str()).unwrap_or("")),
            escape(get("last_image").and_then(|v| v.as_str()).unwrap_or("")),
            fmt_num(get("num_points"), 0),
            fmt_num(get("num_observations"), 0),
            fmt_num(get("mean_track_length"), 2),
            fmt_num(get("mean_reprojection_error"), 3),
        );
    }
    h.push_str("</tbody></table>\n");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn localised_frames_count_as_registered() {
        let summary = serde_json::json!({
            "num_images": 40,
            "num_registered_images": 38,
            "stages": {"extract_s": 4.0, "map_s": 2.0, "localise_s": 0.5},
            "localise": {"num_images": 120, "num_localised": 70, "num_localised_earlier": 2}
        });
        let h = summary_tables(&summary, Some(125));
        assert!(
            h.contains("<th>kept frames (database images)</th><td>120</td>"),
            "{h}"
        );
        assert!(
            h.contains("<th>registered frames</th><td>110 (91.7 % of kept)</td>"),
            "{h}"
        );
        assert!(
            h.contains("<th>of them mapped / localised</th><td>38 / 72 "),
            "{h}"
        );
        assert!(h.contains("<td>localise</td><td>0.50</td>"), "{h}");
        assert!(h.contains("144.0 localised frames/s"), "{h}");
        // A `map` run's summary alone: the mapper's counts.
        let map_only = serde_json::json!({"num_images": 40, "num_registered_images": 38});
        let h = summary_tables(&map_only, None);
        assert!(
            h.contains("<th>registered frames</th><td>38 (95.0 % of kept)</td>"),
            "{h}"
        );
        assert!(!h.contains("localised"), "{h}");
    }

    #[test]
    fn index_in_names() {
        assert_eq!(index_in_name("frame_000123.png"), Some(123));
        assert_eq!(index_in_name("img7.jpg"), Some(7));
        assert_eq!(index_in_name("a.png"), None);
    }

    #[test]
    fn rounding_is_compact() {
        assert_eq!(serde_json::to_string(&r3(0.123456)).unwrap(), "0.123");
        assert_eq!(serde_json::to_string(&r3(-0.0001)).unwrap(), "0.0");
        assert_eq!(r3(f64::NAN), 0.0);
    }

    #[test]
    fn frames_csv_by_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frames.csv");
        std::fs::write(
            &p,
            "index,timestamp_s,kept,reason,sharpness,sharpness_threshold,mean,saturated_fraction,motion\n\
             0,0.000000,1,kept,257.854,128.927,153.826,0.000000,\n\
             1,0.033333,0,blurred,50.000,128.927,153.000,0.000000,2.000\n",
        )
        .unwrap();
        let rows = read_frames_csv(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].reason, "blurred");
        assert_eq!(rows[1].motion, Some(2.0));
        assert_eq!(rows[0].motion, None);
    }

    #[test]
    fn a_run_without_models_still_gets_a_page() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("frames.csv"),
            "index,timestamp_s,kept,reason\n0,0.0,1,kept\n1,0.1,0,blurred\n",
        )
        .unwrap();
        let (html, info) = build_page(dir.path(), &PageOptions::default()).unwrap();
        assert_eq!(info.segments, 0);
        assert_eq!(info.timeline_entries, 2);
        assert!(html.contains("id=\"run-data\""));
        assert!(!html[html.find("id=\"run-data\"").unwrap()..]
            .split("</script>")
            .next()
            .unwrap()
            .contains('<'));
    }

    #[test]
    fn thumbnail_frames_are_spread_and_bounded() {
        let frames: Vec<u64> = (0..2400).map(|i| i * 2).collect();
        let t = thumbnail_frames(&frames, 300);
        assert_eq!(t.len(), 300);
        assert!(t.contains(&0) && t.contains(&4798));
        let v: Vec<u64> = t.into_iter().collect();
        let gaps: Vec<u64> = v.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(gaps.iter().all(|&g| (14..=18).contains(&g)), "{gaps:?}");
        assert_eq!(thumbnail_frames(&frames[..10], 300).len(), 10);
        assert!(thumbnail_frames(&frames, 0).is_empty());
    }

    #[test]
    fn base64_matches_rfc4648() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }

    #[test]
    fn thumbnails_are_small_jpegs() {
        let img = RgbImage::from_fn(320, 240, |x, y| image::Rgb([x as u8, y as u8, 90]));
        let jpeg = thumbnail_jpeg(&img);
        let back = image::load_from_memory(&jpeg).unwrap();
        assert_eq!((back.width(), back.height()), (96, 72));
    }

    #[test]
    fn frames_csv_reads_the_mapper_columns_when_present() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frames.csv");
        std::fs::write(
            &p,
            "index,timestamp_s,kept,reason,status,segment,inliers,reproj_error_px\n\
             0,0.0,1,kept,keyframe,0,250,0.61\n\
             1,0.1,1,kept,localised,0,120,0.9\n\
             2,0.2,1,kept,dropped-by-selection,,,\n\
             3,0.3,0,blurred,,,,\n",
        )
        .unwrap();
        let rows = read_frames_csv(&p).unwrap();
        assert_eq!(rows[0].status.as_deref(), Some("keyframe"));
        assert_eq!(rows[1].segment, Some(0));
        assert_eq!(rows[1].inliers, Some(120.0));
        assert_eq!(rows[0].reproj_error_px, Some(0.61));
        assert_eq!(rows[2].status.as_deref(), Some("dropped-by-selection"));
        assert_eq!(rows[2].segment, None);
        assert_eq!(rows[3].status, None);
        // Without a model, the timeline takes the segment from frames.csv only for a segment
        // that exists: here none, so every kept frame is "not registered" (-1), dropped -2.
        let (html, info) = build_page(dir.path(), &PageOptions::default()).unwrap();
        assert_eq!(info.timeline_entries, 4);
        assert!(html.contains("\"statuses\":[\"dropped-by-selection\",\"keyframe\",\"localised\"]"));
        assert!(html.contains("\"segment\":[-1,-1,-1,-2]"));
    }

    #[test]
    fn the_index_page_has_a_row_per_video() {
        let rows = vec![
            IndexRow {
                name: "a".into(),
                status: "done".into(),
                frames_kept: Some(10),
                frames_registered: Some(9),
                segments: Some(1),
                seconds: Some(12.5),
                report: Some("a/report.html".into()),
                ..Default::default()
            },
            IndexRow {
                name: "b<".into(),
                status: "failed".into(),
                detail: "bad input".into(),
                ..Default::default()
            },
        ];
        let html = build_index_page("t", "/x", &rows);
        assert_eq!(html.matches("<tr class=\"job ").count(), 2);
        assert!(html.contains("href=\"a/report.html\""));
        assert!(html.contains("9 of 10 (90.0 %)"));
        assert!(html.contains("b&lt;") && !html.contains("b<"));
    }
}
