//! Comparison of two reconstructions of the same video (e.g. endosfm against a COLMAP SIFT run, or
//! against ground truth): images matched by name, each segment of A aligned to the segment of B that
//! shares most images with it, then pose, structure and point-cloud metrics.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use endosfm_colmap::Reconstruction;
use nalgebra::Vector3;

use crate::align::AlignOptions;
use crate::nearest::nearest_distances;
use crate::trajectory::{trajectory_errors, PosePair, TrajectoryErrors};
use crate::EvalError;
use endosfm_geometry::stats;

/// One sparse model (a colon segment) with where it came from.
#[derive(Debug, Clone)]
pub struct Segment {
    /// Its name: "0" for a single model, else N of its N/ folder.
    pub label: String,
    /// The model folder it was read from.
    pub path: PathBuf,
    /// The model.
    pub model: Reconstruction,
}

/// Reads every model under `path`: `path` itself when it is a COLMAP model folder, else its
/// `sparse/N/` (an endosfm or COLMAP output folder) or `N/` subfolders, in numeric order.
pub fn load_segments(path: &Path) -> Result<Vec<Segment>, EvalError> {
    if !path.exists() {
        return Err(EvalError::NotFound(path.to_path_buf()));
    }
    if endosfm_colmap::detect_format(path).is_some() {
        let model = Reconstruction::read(path)?;
        return Ok(vec![Segment {
            label: "0".into(),
            path: path.to_path_buf(),
            model,
        }]);
    }
    for parent in [path.join("sparse"), path.to_path_buf()] {
        let Ok(entries) = std::fs::read_dir(&parent) else {
            continue;
        };
        let mut numbered: Vec<(u64, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let n = e.file_name().to_str()?.parse::<u64>().ok()?;
                endosfm_colmap::detect_format(&e.path()).map(|_| (n, e.path()))
            })
            .collect();
        numbered.sort();
        if !numbered.is_empty() {
            return numbered
                .into_iter()
                .map(|(n, p)| {
                    Ok(Segment {
                        label: n.to_string(),
                        model: Reconstruction::read(&p)?,
                        path: p,
                    })
                })
                .collect();
        }
    }
    Err(EvalError::NoModel(path.to_path_buf()))
}

/// Size and quality figures of one model.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelStats {
    /// The segment's label.
    pub label: String,
    /// Registered images.
    pub registered_images: usize,
    /// 3D points.
    pub points3d: usize,
    /// Observations (2D points with a 3D point).
    pub observations: usize,
    /// Mean observations per 3D point.
    pub mean_track_length: f64,
    /// Mean reprojection error (pixels).
    pub mean_reprojection_error_px: f64,
    /// First and last registered image names in frame order.
    pub first_image: Option<String>,
    /// See `first_image`.
    pub last_image: Option<String>,
}

impl ModelStats {
    /// The figures of `segment`.
    pub fn of(segment: &Segment) -> Self {
        let names = registered_names(&segment.model);
        let m = &segment.model;
        Self {
            label: segment.label.clone(),
            registered_images: m.num_registered_images(),
            points3d: m.points3d().len(),
            observations: m.num_observations(),
            mean_track_length: m.mean_track_length(),
            mean_reprojection_error_px: m.mean_reprojection_error(),
            first_image: names.first().cloned(),
            last_image: names.last().cloned(),
        }
    }
}

/// One segment of A against its best-overlapping segment of B.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SegmentComparison {
    /// Label of the segment of A.
    pub a: String,
    /// Label of its best-overlapping segment of B.
    pub b: String,
    /// Images registered in both.
    pub shared_images: usize,
    /// Pose errors of A after aligning it onto B (B's units); `None` when fewer than three shared
    /// images or a degenerate (straight-line) shared trajectory.
    pub trajectory: Option<TrajectoryErrors>,
    /// Angle between consecutive-frame relative translation directions (scale-free), degrees.
    pub relative_translation_angle_deg_median: Option<f64>,
    /// Median distance from each aligned point of A to the nearest point of B, and the reverse,
    /// in units of B's trajectory length over the shared images.
    pub cloud_a_to_b_median: Option<f64>,
    /// See `cloud_a_to_b_median`.
    pub cloud_b_to_a_median: Option<f64>,
}

/// The full comparison of A against B.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Comparison {
    /// Every model of A.
    pub a_models: Vec<ModelStats>,
    /// Every model of B.
    pub b_models: Vec<ModelStats>,
    /// Images registered in some model of A.
    pub images_registered_a: usize,
    /// Images registered in some model of B.
    pub images_registered_b: usize,
    /// Images registered in both.
    pub images_registered_both: usize,
    /// Each segment of A against its best-overlapping segment of B.
    pub segments: Vec<SegmentComparison>,
}

/// Registered image names in frame order (natural order: digit runs compare as numbers).
pub fn registered_names(model: &Reconstruction) -> Vec<String> {
    let mut names: Vec<String> = model
        .images()
        .values()
        .filter(|i| i.is_registered())
        .map(|i| i.name.clone())
        .collect();
    names.sort_by(|a, b| natural_cmp(a, b));
    names
}

/// Compares A against B. Each A segment is aligned to the B segment it shares most images with.
pub fn compare(a: &[Segment], b: &[Segment], options: &AlignOptions) -> Comparison {
    let names_a: BTreeSet<String> = a.iter().flat_map(|s| registered_names(&s.model)).collect();
    let names_b: BTreeSet<String> = b.iter().flat_map(|s| registered_names(&s.model)).collect();
    let segments = a
        .iter()
        .filter_map(|sa| {
            let mine: BTreeSet<String> = registered_names(&sa.model).into_iter().collect();
            let (best, shared) = b
                .iter()
                .map(|sb| {
                    (
                        sb,
                        registered_names(&sb.model)
                            .iter()
                            .filter(|n| mine.contains(*n))
                            .count(),
                    )
                })
                .max_by_key(|(_, n)| *n)?;
            (shared > 0).then(|| compare_segments(sa, best, options))
        })
        .collect();
    Comparison {
        a_models: a.iter().map(ModelStats::of).collect(),
        b_models: b.iter().map(ModelStats::of).collect(),
        images_registered_a: names_a.len(),
        images_registered_b: names_b.len(),
        images_registered_both: names_a.intersection(&names_b).count(),
        segments,
    }
}

/// Pose pairs (reference = `b`, estimate = `a`) of the images registered in both, in frame order.
pub fn shared_pose_pairs(a: &Reconstruction, b: &Reconstruction) -> Vec<PosePair> {
    let by_name = |m: &Reconstruction| -> BTreeMap<String, endosfm_geometry::Rigid3> {
        m.images()
            .values()
            .filter_map(|i| Some((i.name.clone(), i.cam_from_world?)))
            .collect()
    };
    let (pa, pb) = (by_name(a), by_name(b));
    let mut names: Vec<&String> = pa.keys().filter(|n| pb.contains_key(*n)).collect();
    names.sort_by(|x, y| natural_cmp(x, y));
    names
        .into_iter()
        .map(|n| PosePair {
            reference: pb[n],
            estimate: pa[n],
        })
        .collect()
}

fn compare_segments(a: &Segment, b: &Segment, options: &AlignOptions) -> SegmentComparison {
    let pairs = shared_pose_pairs(&a.model, &b.model);
    let trajectory = trajectory_errors(&pairs, options);
    let relative_angles: Vec<f64> = pairs
        .windows(2)
        .filter_map(|w| {
            let tr = (w[1].reference * w[0].reference.inverse()).translation;
            let te = (w[1].estimate * w[0].estimate.inverse()).translation;
            let (nr, ne) = (tr.norm(), te.norm());
            (nr > 0.0 && ne > 0.0).then(|| {
                (tr.dot(&te) / (nr * ne))
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees()
            })
        })
        .collect();
    let (mut cloud_a_to_b_median, mut cloud_b_to_a_median) = (None, None);
    if let Some(t) = &trajectory {
        if t.reference_path_length > 0.0 {
            let sim3 = t.sim3;
            let pa: Vec<Vector3<f64>> = a
                .model
                .points3d()
                .values()
                .map(|p| sim3.transform_point(&p.xyz))
                .collect();
            let pb: Vec<Vector3<f64>> = b.model.points3d().values().map(|p| p.xyz).collect();
            let norm = t.reference_path_length;
            cloud_a_to_b_median = stats::median(&nearest_distances(&pa, &pb)).map(|d| d / norm);
            cloud_b_to_a_median = stats::median(&nearest_distances(&pb, &pa)).map(|d| d / norm);
        }
    }
    SegmentComparison {
        a: a.label.clone(),
        b: b.label.clone(),
        shared_images: pairs.len(),
        trajectory,
        relative_translation_angle_deg_median: stats::median(&relative_angles),
        cloud_a_to_b_median,
        cloud_b_to_a_median,
    }
}

/// Natural order: runs of digits compare by value, so `frame_10` follows `frame_9`.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, _) => return std::cmp::Ordering::Less,
            (_, None) => return std::cmp::Ordering::Greater,
            (Some(c), Some(d)) if c.is_ascii_digit() && d.is_ascii_digit() => {
                let i = x.iter().take_while(|c| c.is_ascii_digit()).count();
                let j = y.iter().take_while(|c| c.is_ascii_digit()).count();
                let (nx, ny) = (trim_zeros(&x[..i]), trim_zeros(&y[..j]));
                let ord = nx.len().cmp(&ny.len()).then_with(|| nx.cmp(ny));
                if ord != std::cmp::Ordering::Equal {
                    return ord;
                }
                x = &x[i..];
                y = &y[j..];
            }
            (Some(c), Some(d)) => {
                if c != d {
                    return c.cmp(d);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

fn trim_zeros(digits: &[u8]) -> &[u8] {
    let k = digits.iter().take_while(|&&c| c == b'0').count();
    &digits[k.min(digits.len().saturating_sub(1))..]
}

#[cfg(test)]
mod tests {
    use super::natural_cmp;
    use std::cmp::Ordering::*;

    #[test]
    fn natural_order() {
        assert_eq!(natural_cmp("frame_9.png", "frame_10.png"), Less);
        assert_eq!(natural_cmp("frame_000010.png", "frame_000009.png"), Greater);
        assert_eq!(natural_cmp("a2b", "a02b"), Greater); // equal value: ties broken by text
        assert_eq!(natural_cmp("img", "img1"), Less);
    }
}
