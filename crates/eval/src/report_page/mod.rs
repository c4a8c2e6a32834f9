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

mod data;
mod frames;
mod tables;

use data::*;
use frames::*;
use tables::*;

/// The page's JavaScript renderer and style (written for this page; no third-party code).
const SCRIPT: &str = include_str!("script.js");
const STYLE: &str = include_str!("style.css");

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
    /// Its segments (one model, or one per segment of another run).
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
    /// Trajectories to draw beside ours and measure against.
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

/// How frame selection ended for the decoded frames of a run (RUN/frames.csv).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SelectionCounts {
    /// Decoded frames listed.
    pub decoded: usize,
    /// Frames kept by the selection.
    pub kept: usize,
    /// Dropped frames per reason (`blurred`, `underexposed`, ...).
    pub dropped: BTreeMap<String, usize>,
}

/// [`SelectionCounts`] of RUN/frames.csv (None without one).
pub fn selection_counts(run: &Path) -> Result<Option<SelectionCounts>, EvalError> {
    let path = run.join("frames.csv");
    if !path.is_file() {
        return Ok(None);
    }
    let mut counts = SelectionCounts::default();
    for row in read_frames_csv(&path)? {
        counts.decoded += 1;
        if row.reason == "kept" {
            counts.kept += 1;
        } else {
            *counts.dropped.entry(row.reason).or_default() += 1;
        }
    }
    Ok(Some(counts))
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
    /// The video's job name.
    pub name: String,
    /// pending / running / done / failed.
    pub status: String,
    /// The error, or where it ran.
    pub detail: String,
    /// Frames kept (database images), once known.
    pub frames_kept: Option<u64>,
    /// Frames registered in a model, once known.
    pub frames_registered: Option<u64>,
    /// Models written, once known.
    pub segments: Option<usize>,
    /// Wall time of its run, once done.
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
    fn selection_counts_count_kept_and_dropped_frames_per_reason() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(selection_counts(dir.path()).unwrap(), None);
        std::fs::write(
            dir.path().join("frames.csv"),
            "index,timestamp_s,kept,reason\n0,0.0,1,kept\n1,0.1,0,blurred\n2,0.2,0,underexposed\n3,0.3,0,blurred\n",
        )
        .unwrap();
        let counts = selection_counts(dir.path()).unwrap().unwrap();
        assert_eq!((counts.decoded, counts.kept), (4, 1));
        let dropped: Vec<(&str, usize)> = counts
            .dropped
            .iter()
            .map(|(r, &n)| (r.as_str(), n))
            .collect();
        assert_eq!(dropped, [("blurred", 2), ("underexposed", 1)]);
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
