//! The run page (`endosfm view`): one self-contained HTML file with the sparse models' points and
//! camera paths (a canvas renderer written for this page, no external script), the video's
//! timeline from frames.csv (every decoded frame: registered in which segment, kept but not
//! registered, dropped and why) and the per-stage times and mapper statistics from summary.json.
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
use nalgebra::{Matrix3, Vector2, Vector3};

use crate::compare::{load_segments, Segment};
use crate::EvalError;

/// The page's JavaScript renderer and style (written for this page; no third-party code).
const SCRIPT: &str = include_str!("report_page.js");
const STYLE: &str = include_str!("report_page.css");

/// Points embedded in a page by default; more are decimated deterministically.
pub const DEFAULT_MAX_POINTS: usize = 200_000;

/// What to put on the page.
#[derive(Debug, Clone)]
pub struct PageOptions {
    /// At most this many points are embedded (a deterministic uniform subset beyond).
    pub max_points: usize,
}

impl Default for PageOptions {
    fn default() -> Self {
        PageOptions {
            max_points: DEFAULT_MAX_POINTS,
        }
    }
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
    let mut json = serde_json::to_string(&data.to_json(run))
        .map_err(|e| EvalError::Invalid(format!("page data: {e}")))?;
    // Inside <script>: no '<' at all, so neither "</script>" nor "<!--" can occur.
    json = json.replace('<', "\\u003c");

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

    html.push_str("<section id=\"model\">\n<h2>Sparse model</h2>\n");
    let _ = writeln!(
        html,
        "<p class=\"note\">{} segment(s), {} points; {}. Each segment is its own model (segments \
         are not registered to each other): each is centred, scaled to unit radius and placed \
         beside the previous one. Drag to rotate, shift-drag or right-drag to pan, wheel to \
         zoom, click a point for its track length and reprojection error.</p>",
        segments.len(),
        data.total_points,
        if data.shown_points < data.total_points {
            format!(
                "{} shown (a deterministic uniform subset: the display budget is {} points)",
                data.shown_points, options.max_points
            )
        } else {
            "all shown".to_string()
        }
    );
    html.push_str(
        "<div class=\"controls\"><label><input type=\"checkbox\" id=\"show-points\" checked> points</label>\
         <label><input type=\"checkbox\" id=\"show-cams\" checked> cameras</label>\
         <label><input type=\"checkbox\" id=\"seg-colors\"> colour by segment</label>\
         <label>point size <input type=\"range\" id=\"point-size\" min=\"1\" max=\"5\" value=\"2\"></label>\
         <button id=\"reset-view\">reset view</button></div>\n\
         <div id=\"view-wrap\"><canvas id=\"view\"></canvas><div id=\"pick\"></div></div>\n\
         <div id=\"seg-legend\" class=\"legend\"></div>\n</section>\n",
    );

    html.push_str("<section id=\"timeline-section\">\n<h2>Video timeline</h2>\n");
    match &frames {
        Some(rows) => {
            let _ = writeln!(
                html,
                "<p class=\"note\">One cell per decoded frame ({} in frames.csv), in decode order; \
                 hover for the frame's decision and measurements, click a registered frame to \
                 mark its camera.</p>",
                rows.len()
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

    html.push_str("<section id=\"stats\">\n<h2>Stages and mapper statistics</h2>\n");
    match &summary {
        Some(s) => html.push_str(&summary_tables(s, frames.as_ref().map(|f| f.len()))),
        None => html.push_str("<p class=\"note\">No summary.json in this run folder.</p>\n"),
    }
    html.push_str("</section>\n");

    html.push_str("<script type=\"application/json\" id=\"run-data\">");
    html.push_str(&json);
    html.push_str("</script>\n<script>\n");
    html.push_str(SCRIPT);
    html.push_str("</script>\n</body>\n</html>\n");

    let info = PageInfo {
        segments: segments.len(),
        total_points: data.total_points,
        shown_points: data.shown_points,
        timeline_entries: frames.as_ref().map_or(0, |f| f.len()),
        bytes: html.len(),
    };
    Ok((html, info))
}

/// Writes the page of `run` to `out` (through a temporary file and a rename).
pub fn write_page(run: &Path, out: &Path, options: &PageOptions) -> Result<PageInfo, EvalError> {
    let (html, info) = build_page(run, options)?;
    let mut tmp = out.as_os_str().to_owned();
    tmp.push(format!(".tmp-{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, html.as_bytes())
        .map_err(|e| EvalError::Invalid(format!("writing {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, out)
        .map_err(|e| EvalError::Invalid(format!("writing {}: {e}", out.display())))?;
    Ok(info)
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

/// Everything the script draws.
struct PageData {
    total_points: usize,
    shown_points: usize,
    xyz: Vec<f64>,
    rgb: Vec<u32>,
    seg: Vec<usize>,
    track: Vec<usize>,
    err: Vec<f64>,
    ids: Vec<u64>,
    segments: Vec<SegmentData>,
    frames: Vec<FrameRow>,
    frame_segment: Vec<i64>,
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
        // Which points to embed: the `max_points` smallest hashes of (segment, point id).
        let mut all: Vec<(u64, usize, u64)> = Vec::new();
        for (k, s) in segments.iter().enumerate() {
            for &id in s.model.points3d().keys() {
                all.push((splitmix64(((k as u64) << 48) ^ id), k, id));
            }
        }
        let total_points = all.len();
        if all.len() > options.max_points {
            all.select_nth_unstable(options.max_points);
            all.truncate(options.max_points);
        }
        all.sort_by_key(|&(_, k, id)| (k, id));

        let mut data = PageData {
            total_points,
            shown_points: all.len(),
            xyz: Vec::with_capacity(all.len() * 3),
            rgb: Vec::with_capacity(all.len()),
            seg: Vec::with_capacity(all.len()),
            track: Vec::with_capacity(all.len()),
            err: Vec::with_capacity(all.len()),
            ids: Vec::with_capacity(all.len()),
            segments: Vec::new(),
            frames: frames.map(<[FrameRow]>::to_vec).unwrap_or_default(),
            frame_segment: Vec::new(),
        };
        let mut registered: BTreeMap<u64, usize> = BTreeMap::new();
        let mut display = Vec::new();
        let mut x_next = 0.0;
        for (k, s) in segments.iter().enumerate() {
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
            frame.offset = Vector3::new(x_next - lo, 0.0, 0.0);
            x_next += hi - lo + 0.5;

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
            data.segments.push(SegmentData {
                label: s.label.clone(),
                color: PALETTE[k % PALETTE.len()],
                num_points: s.model.points3d().len(),
                cameras,
            });
            display.push(frame);
        }
        for &(_, k, id) in &all {
            let p = &segments[k].model.points3d()[&id];
            let v = display[k].apply(&p.xyz);
            data.xyz.extend([r3(v.x), r3(v.y), r3(v.z)]);
            let [r, g, b] = p.color;
            data.rgb
                .push((u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(b));
            data.seg.push(k);
            data.track.push(p.track.len());
            data.err.push(r3(p.error));
            data.ids.push(id);
        }
        data.frame_segment = data
            .frames
            .iter()
            .map(|f| {
                if f.reason != "kept" {
                    -2
                } else {
                    registered.get(&f.index).map_or(-1, |&k| k as i64)
                }
            })
            .collect();
        data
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
        let rd = |x: f64| r3(x);
        json!({
            "run": run.display().to_string(),
            "total_points": self.total_points,
            "shown_points": self.shown_points,
            "points": {
                "xyz": self.xyz,
                "rgb": self.rgb,
                "seg": self.seg,
                "track": self.track,
                "err": self.err,
                "id": self.ids,
            },
            "segments": segments,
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
            },
        })
    }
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
    let kept = s.get("num_images").and_then(serde_json::Value::as_u64);
    let registered = s
        .get("num_registered_images")
        .and_then(serde_json::Value::as_u64);
    let stages = s.get("stages").and_then(serde_json::Value::as_object);
    h.push_str("<table id=\"stage-table\"><thead><tr><th>stage</th><th>time (s)</th><th>share</th><th>throughput</th></tr></thead><tbody>\n");
    match stages {
        Some(st) => {
            let total: f64 = st.values().filter_map(serde_json::Value::as_f64).sum();
            for (stage, what, count) in [
                ("extract", "decoded frames", decoded.map(|d| d as u64)),
                ("match", "kept frames", kept),
                ("refine", "kept frames", kept),
                ("map", "registered frames", registered),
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

    // Segments.
    h.push_str("<table id=\"segment-table\"><thead><tr><th>segment</th><th>frames</th><th>first .. last</th><th>points</th><th>observations</th><th>mean track length</th><th>mean reprojection error (px)</th></tr></thead><tbody>\n");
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
    h
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
