//! Accuracy of mapper output against ground-truth poses, measured with the eval crate.

use std::collections::BTreeMap;

use endosfm_eval::{pose_pairs_by_id, trajectory_errors, AlignOptions};
use endosfm_geometry::stats;
use endosfm_geometry::Rigid3;
use endosfm_sfm::mapper::Segment;

/// The segment's poses by image id.
pub fn poses(segment: &Segment) -> BTreeMap<u32, Rigid3> {
    segment
        .images
        .iter()
        .map(|(&id, image)| (id, image.cam_from_world))
        .collect()
}

/// (median rotation error in degrees, ATE RMSE, ground-truth path length) of the `estimate` poses
/// (cam_from_world by image id) against `truth`, as the eval crate measures every run.
pub fn accuracy(
    estimate: &BTreeMap<u32, Rigid3>,
    truth: &BTreeMap<u32, Rigid3>,
) -> Option<(f64, f64, f64)> {
    let t = trajectory_errors(&pose_pairs_by_id(estimate, truth), &AlignOptions::default())?;
    let rot = stats::median(&t.rotation_errors_deg)?;
    Some((rot, t.ate_rmse, t.reference_path_length))
}
