//! frames.csv as the page reads it, and the decoded frame of each image name.

use super::*;

/// One row of frames.csv, as far as the page needs it.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct FrameRow {
    pub(super) index: u64,
    pub(super) timestamp_s: f64,
    pub(super) reason: String,
    pub(super) sharpness: f64,
    pub(super) sharpness_threshold: f64,
    pub(super) mean: f64,
    pub(super) saturated_fraction: f64,
    pub(super) motion: Option<f64>,
    /// The mapper's columns (when frames.csv has them): keyframe / localised /
    /// dropped-by-selection / unregistered, the segment, inliers, reprojection error.
    pub(super) status: Option<String>,
    pub(super) segment: Option<i64>,
    pub(super) inliers: Option<f64>,
    pub(super) reproj_error_px: Option<f64>,
}

/// Reads frames.csv (columns found by name in the header, so added columns do not break it).
pub(super) fn read_frames_csv(path: &Path) -> Result<Vec<FrameRow>, EvalError> {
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
pub(super) fn frame_indices(run: &Path, frames: Option<&[FrameRow]>) -> HashMap<String, u64> {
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
pub(super) fn index_in_name(name: &str) -> Option<u64> {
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
