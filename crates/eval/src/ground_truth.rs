//! Evaluation of reconstructed segments against a synthetic scene's exact ground truth: how much
//! of the video was registered, in how many segments, and how accurately (ATE, RTE, ROT after a
//! Sim3 per segment; rotation-error percentiles as in the E-SuperPoint paper's Table 3).

use std::path::Path;

use endosfm_colmap::Reconstruction;

use crate::align::AlignOptions;
use crate::compare::{load_segments, registered_names, shared_pose_pairs, Segment};
use crate::surface::{surface_errors, SurfaceErrors, WallTruth};
use crate::trajectory::{trajectory_errors, TrajectoryErrors};
use crate::EvalError;
use endosfm_geometry::stats;

/// The percentiles reported for rotation errors (the paper's Table 3).
pub const ROTATION_PERCENTILES: [f64; 5] = [10.0, 20.0, 30.0, 40.0, 50.0];

/// One reconstructed segment against ground truth.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SegmentAccuracy {
    /// The segment's label.
    pub label: String,
    /// Its registered frames present in the ground truth.
    pub frames: usize,
    /// First of those frames in frame (natural name) order.
    pub first_image: Option<String>,
    /// Last of those frames in frame (natural name) order.
    pub last_image: Option<String>,
    /// Pose errors after the robust Sim3 alignment; None when it could not be aligned.
    pub trajectory: Option<TrajectoryErrors>,
    /// Per-frame rotation error after alignment at [`ROTATION_PERCENTILES`], degrees.
    pub rotation_error_percentiles_deg: Vec<f64>,
    /// The points' distances to the true wall ([`add_surface_errors`]); None without a wall
    /// truth or an alignment.
    pub surface: Option<SurfaceErrors>,
}

/// The whole evaluation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroundTruthReport {
    /// Registered frames of the ground truth.
    pub ground_truth_frames: usize,
    /// Frames registered in at least one segment (and present in the ground truth).
    pub registered_frames: usize,
    /// `registered_frames / ground_truth_frames`.
    pub registered_fraction: f64,
    /// Frames of the largest segment.
    pub largest_segment_frames: usize,
    /// `largest_segment_frames / ground_truth_frames`.
    pub largest_segment_fraction: f64,
    /// Every segment, in the order given.
    pub segments: Vec<SegmentAccuracy>,
    /// Frame-weighted means over segments with a trajectory.
    pub mean_ate_fraction_of_path: Option<f64>,
    /// Frame-weighted mean of the segments' mean relative rotation errors (degrees).
    pub mean_rot_deg: Option<f64>,
}

/// Finds the ground-truth model for `--scene-gt`: a COLMAP model folder, a rendered scene's output
/// folder (its `sparse/0`), or that folder's `gt/` subfolder.
pub fn load_ground_truth(path: &Path) -> Result<Reconstruction, EvalError> {
    let scene_root = if path.join("poses.csv").is_file() {
        path.parent().unwrap_or(path)
    } else {
        path
    };
    let mut segments = load_segments(scene_root)?;
    if segments.len() != 1 {
        return Err(EvalError::Invalid(format!(
            "{}: expected one ground-truth model, found {}",
            scene_root.display(),
            segments.len()
        )));
    }
    Ok(segments.remove(0).model)
}

/// Adds each aligned segment's surface errors against `wall` (the segments of `report` are those
/// of `estimate`, in order, as [`evaluate`] made them).
pub fn add_surface_errors(
    report: &mut GroundTruthReport,
    estimate: &[Segment],
    truth: &Reconstruction,
    wall: &dyn WallTruth,
) {
    for (accuracy, segment) in report.segments.iter_mut().zip(estimate) {
        if let Some(t) = &accuracy.trajectory {
            accuracy.surface = surface_errors(&segment.model, truth, &t.sim3, wall);
        }
    }
}

/// Evaluates `estimate`'s segments against `truth`.
pub fn evaluate(
    estimate: &[Segment],
    truth: &Reconstruction,
    options: &AlignOptions,
) -> GroundTruthReport {
    let truth_names: std::collections::BTreeSet<String> =
        registered_names(truth).into_iter().collect();
    let total = truth_names.len();
    let mut registered = std::collections::BTreeSet::new();
    let mut segments = Vec::new();
    for s in estimate {
        let names: Vec<String> = registered_names(&s.model)
            .into_iter()
            .filter(|n| truth_names.contains(n))
            .collect();
        registered.extend(names.iter().cloned());
        let pairs = shared_pose_pairs(&s.model, truth);
        let trajectory = trajectory_errors(&pairs, options);
        let rotation_error_percentiles_deg = trajectory
            .as_ref()
            .map(|t| {
                ROTATION_PERCENTILES
                    .iter()
                    .filter_map(|&q| stats::percentile(&t.rotation_errors_deg, q))
                    .collect()
            })
            .unwrap_or_default();
        segments.push(SegmentAccuracy {
            label: s.label.clone(),
            frames: names.len(),
            first_image: names.first().cloned(),
            last_image: names.last().cloned(),
            trajectory,
            rotation_error_percentiles_deg,
            surface: None,
        });
    }
    let largest = segments.iter().map(|s| s.frames).max().unwrap_or(0);
    let weighted = |f: &dyn Fn(&TrajectoryErrors) -> f64| -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0usize);
        for s in &segments {
            if let Some(t) = &s.trajectory {
                sum += f(t) * s.frames as f64;
                n += s.frames;
            }
        }
        (n > 0).then(|| sum / n as f64)
    };
    let frac = |n: usize| {
        if total > 0 {
            n as f64 / total as f64
        } else {
            0.0
        }
    };
    GroundTruthReport {
        ground_truth_frames: total,
        registered_frames: registered.len(),
        registered_fraction: frac(registered.len()),
        largest_segment_frames: largest,
        largest_segment_fraction: frac(largest),
        mean_ate_fraction_of_path: weighted(&|t| t.ate_fraction_of_path),
        mean_rot_deg: weighted(&|t| t.rot_mean_deg),
        segments,
    }
}
