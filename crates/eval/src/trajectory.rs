//! Trajectory accuracy against a reference (ground truth or another reconstruction), after a robust
//! Sim3 alignment: ATE, RTE and ROT as the SimCol3D challenge reports them, plus per-frame rotation
//! errors for the paper's percentile tables.
//!
//! Definitions (all on frames present in both trajectories, in frame order):
//! - ATE: root mean square of the camera-centre distances after aligning the estimate onto the
//!   reference with a Sim3 (units of the reference; also given as a fraction of its path length).
//! - RTE: mean, over consecutive frame pairs, of `|t_ref - s * t_est|` where `t` is the translation of
//!   the relative pose `cam_{i+1}_from_cam_i` and `s` the alignment scale (reference units).
//! - ROT: mean, over the same pairs, of the angle between the relative rotations (degrees).
//! - Rotation error per frame: angle between the reference orientation and the aligned estimate's.

use std::collections::BTreeMap;

use endosfm_geometry::{rotation_angle_between, Rigid3, Sim3};
use nalgebra::Vector3;

use crate::align::{robust_sim3, AlignOptions, Alignment};

use endosfm_geometry::stats;

/// One frame present in both trajectories.
#[derive(Debug, Clone, Copy)]
pub struct PosePair {
    /// The reference pose (cam_from_world).
    pub reference: Rigid3,
    /// The estimated pose (cam_from_world).
    pub estimate: Rigid3,
}

/// Accuracy of an estimated trajectory.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrajectoryErrors {
    /// The alignment `reference ≈ sim3(estimate)` the errors were measured under.
    #[serde(skip)]
    pub sim3: Sim3,
    /// Frames in both trajectories.
    pub frames: usize,
    /// Frames within the alignment's inlier threshold.
    pub alignment_inliers: usize,
    /// Scale of the alignment (reference units per estimate unit).
    pub alignment_scale: f64,
    /// Length of the reference camera path over the frames, in frame order.
    pub reference_path_length: f64,
    /// Absolute trajectory error: RMS of the aligned camera-centre errors (reference units).
    pub ate_rmse: f64,
    /// Median of the aligned camera-centre errors.
    pub ate_median: f64,
    /// Largest aligned camera-centre error.
    pub ate_max: f64,
    /// `ate_rmse / reference_path_length` (0 when the path has no length).
    pub ate_fraction_of_path: f64,
    /// Relative translation error: mean over consecutive frames of the relative translations' difference (reference units, the estimate scaled).
    pub rte_mean: f64,
    /// Relative rotation error: mean over consecutive frames of the relative rotations' angle (degrees).
    pub rot_mean_deg: f64,
    /// Per-frame position errors after alignment (reference units), in frame order.
    pub position_errors: Vec<f64>,
    /// Per-frame rotation errors after alignment (degrees), in frame order.
    pub rotation_errors_deg: Vec<f64>,
}

/// The frames of `estimate` that `reference` has too (cam_from_world poses by image id), in id
/// order.
pub fn pose_pairs_by_id(
    estimate: &BTreeMap<u32, Rigid3>,
    reference: &BTreeMap<u32, Rigid3>,
) -> Vec<PosePair> {
    estimate
        .iter()
        .filter_map(|(id, &estimate)| {
            reference.get(id).map(|&reference| PosePair {
                reference,
                estimate,
            })
        })
        .collect()
}

/// Aligns `pairs`' estimates onto their references and measures the errors. `None` when fewer than
/// two frames are shared or the estimated centres all coincide.
///
/// Positions (ATE, RTE) are measured under the robust Sim3 of the camera centres, as SimCol3D does.
/// Orientations are measured under a whole-pose alignment of the same inlier frames: the chordal
/// mean of their orientation offsets, with scale and translation fitted to the centres under that
/// rotation. Centres alone leave the roll about a straight path undetermined (and are degenerate
/// when collinear, where the pose alignment serves for positions too), which would show up as a
/// spurious rotation error of every frame.
pub fn trajectory_errors(pairs: &[PosePair], options: &AlignOptions) -> Option<TrajectoryErrors> {
    if pairs.len() < 2 {
        return None;
    }
    let reference: Vec<Vector3<f64>> = pairs.iter().map(|p| p.reference.center()).collect();
    let estimate: Vec<Vector3<f64>> = pairs.iter().map(|p| p.estimate.center()).collect();
    let inliers = match robust_sim3(&estimate, &reference, options) {
        Some(Alignment { inliers, .. }) if inliers.iter().filter(|&&b| b).count() >= 2 => inliers,
        _ => vec![true; pairs.len()],
    };
    let sim3 = pose_alignment(pairs, &inliers)?;
    Some(errors_given_alignment(
        pairs,
        &sim3,
        inliers.iter().filter(|&&b| b).count(),
    ))
}

/// The Sim3 `reference ≈ S(estimate)` from the selected pairs' orientations (rotation) and centres
/// (scale, translation). `None` when the selected estimated centres coincide.
pub fn pose_alignment(pairs: &[PosePair], selected: &[bool]) -> Option<Sim3> {
    // transform_pose turns R_est into R_est * R_s^T, so R_s ≈ R_ref^T R_est for every frame.
    let mut sum = nalgebra::Matrix3::zeros();
    let (mut n, mut mean_est, mut mean_ref) = (0usize, Vector3::zeros(), Vector3::zeros());
    for (p, _) in pairs.iter().zip(selected).filter(|(_, &s)| s) {
        let offset = p.reference.rotation.inverse() * p.estimate.rotation;
        sum += offset.to_rotation_matrix().into_inner();
        mean_est += p.estimate.center();
        mean_ref += p.reference.center();
        n += 1;
    }
    if n < 2 {
        return None;
    }
    let (mean_est, mean_ref) = (mean_est / n as f64, mean_ref / n as f64);
    let svd = sum.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = nalgebra::Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let rotation = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(r),
    );
    let (mut num, mut den) = (0.0, 0.0);
    for (p, _) in pairs.iter().zip(selected).filter(|(_, &s)| s) {
        let e = rotation * (p.estimate.center() - mean_est);
        num += e.dot(&(p.reference.center() - mean_ref));
        den += e.norm_squared();
    }
    if !(den > 0.0) || !(num > 0.0) {
        return None;
    }
    let scale = num / den;
    Some(Sim3::new(
        scale,
        rotation,
        mean_ref - scale * (rotation * mean_est),
    ))
}

/// The errors of `pairs` under a given alignment `reference ≈ sim3(estimate)`.
pub fn errors_given_alignment(
    pairs: &[PosePair],
    sim3: &Sim3,
    alignment_inliers: usize,
) -> TrajectoryErrors {
    let mut position_errors = Vec::with_capacity(pairs.len());
    let mut rotation_errors_deg = Vec::with_capacity(pairs.len());
    for p in pairs {
        let aligned = sim3.transform_pose(&p.estimate);
        position_errors.push((aligned.center() - p.reference.center()).norm());
        rotation_errors_deg
            .push(rotation_angle_between(&aligned.rotation, &p.reference.rotation).to_degrees());
    }
    let mut rte = Vec::new();
    let mut rot = Vec::new();
    for w in pairs.windows(2) {
        let rel_ref = w[1].reference * w[0].reference.inverse();
        let rel_est = w[1].estimate * w[0].estimate.inverse();
        rte.push((rel_ref.translation - sim3.scale * rel_est.translation).norm());
        rot.push(rotation_angle_between(&rel_ref.rotation, &rel_est.rotation).to_degrees());
    }
    let reference_path_length: f64 = pairs
        .windows(2)
        .map(|w| (w[1].reference.center() - w[0].reference.center()).norm())
        .sum();
    let ate_rmse = stats::rms(&position_errors).unwrap_or(0.0);
    TrajectoryErrors {
        sim3: *sim3,
        frames: pairs.len(),
        alignment_inliers,
        alignment_scale: sim3.scale,
        reference_path_length,
        ate_rmse,
        ate_median: stats::median(&position_errors).unwrap_or(0.0),
        ate_max: position_errors.iter().copied().fold(0.0, f64::max),
        ate_fraction_of_path: if reference_path_length > 0.0 {
            ate_rmse / reference_path_length
        } else {
            0.0
        },
        rte_mean: stats::mean(&rte).unwrap_or(0.0),
        rot_mean_deg: stats::mean(&rot).unwrap_or(0.0),
        position_errors,
        rotation_errors_deg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// Cameras on a curve looking along +z of their own frame, with some rotation variety.
    fn reference_poses(n: usize) -> Vec<Rigid3> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.1;
                let world_from_cam = Rigid3::new(
                    UnitQuaternion::from_euler_angles(0.1 * t, 0.3 * t.sin(), 0.05 * i as f64),
                    Vector3::new(t.sin(), 0.5 * (2.0 * t).cos(), t),
                );
                world_from_cam.inverse()
            })
            .collect()
    }

    #[test]
    fn pose_pairs_by_id_keep_the_shared_ids_in_order() {
        let poses = reference_poses(4);
        let estimate: BTreeMap<u32, Rigid3> = [(3, poses[0]), (1, poses[1]), (7, poses[2])].into();
        let reference: BTreeMap<u32, Rigid3> = [(1, poses[3]), (3, poses[2])].into();
        let pairs = pose_pairs_by_id(&estimate, &reference);
        assert_eq!(pairs.len(), 2);
        assert_eq!(
            (pairs[0].estimate, pairs[0].reference),
            (poses[1], poses[3])
        );
        assert_eq!(
            (pairs[1].estimate, pairs[1].reference),
            (poses[0], poses[2])
        );
    }

    #[test]
    fn an_exactly_similar_trajectory_has_zero_error() {
        let reference = reference_poses(30);
        // estimate = the reference seen in another world frame: est = inverse(S) applied.
        let s = Sim3::new(
            0.25,
            UnitQuaternion::from_euler_angles(0.4, 0.1, -0.9),
            Vector3::new(-1.0, 2.0, 3.0),
        );
        let pairs: Vec<_> = reference
            .iter()
            .map(|r| PosePair {
                reference: *r,
                estimate: s.inverse().transform_pose(r),
            })
            .collect();
        let e = trajectory_errors(&pairs, &AlignOptions::default()).unwrap();
        assert_eq!(e.frames, 30);
        assert_eq!(e.alignment_inliers, 30);
        assert!(
            (e.alignment_scale - 0.25).abs() < 1e-9,
            "{}",
            e.alignment_scale
        );
        assert!(
            e.ate_rmse < 1e-9 && e.rte_mean < 1e-9 && e.rot_mean_deg < 1e-6,
            "{e:?}"
        );
        assert!(e.rotation_errors_deg.iter().all(|&r| r < 1e-6));
    }

    #[test]
    fn a_straight_trajectory_with_roll_is_aligned_by_orientations() {
        // Collinear centres (forward motion down a straight lumen) with a varying roll: centres alone
        // cannot fix the rotation about the line, orientations can.
        let reference: Vec<Rigid3> = (0..20)
            .map(|i| {
                let world_from_cam = Rigid3::new(
                    UnitQuaternion::from_euler_angles(0.0, 0.0, 0.05 * i as f64),
                    Vector3::new(0.0, 0.0, i as f64),
                );
                world_from_cam.inverse()
            })
            .collect();
        let s = Sim3::new(
            1.7,
            UnitQuaternion::from_euler_angles(0.3, 0.8, -0.2),
            Vector3::new(0.5, 0.0, 2.0),
        );
        let pairs: Vec<_> = reference
            .iter()
            .map(|r| PosePair {
                reference: *r,
                estimate: s.inverse().transform_pose(r),
            })
            .collect();
        let e = trajectory_errors(&pairs, &AlignOptions::default()).unwrap();
        assert!(
            e.ate_rmse < 1e-9 && e.rotation_errors_deg.iter().all(|&r| r < 1e-6),
            "{e:?}"
        );
        assert!((e.alignment_scale - 1.7).abs() < 1e-9);
    }

    #[test]
    fn hand_computed_values() {
        // Reference: identity rotations, centres at x = 0, 1, 2, 3 (path length 3).
        // Estimate: the same, but the third camera is displaced by 0.3 along y and rotated 10° about z.
        let centre_pose =
            |x: f64| Rigid3::new(UnitQuaternion::identity(), Vector3::new(-x, 0.0, 0.0));
        let reference: Vec<_> = (0..4).map(|i| centre_pose(i as f64)).collect();
        let mut estimate = reference.clone();
        let rot = UnitQuaternion::from_euler_angles(0.0, 0.0, 10f64.to_radians());
        let c = Vector3::new(2.0, 0.3, 0.0);
        estimate[2] = Rigid3::new(rot, -(rot * c));
        let pairs: Vec<_> = reference
            .iter()
            .zip(&estimate)
            .map(|(r, e)| PosePair {
                reference: *r,
                estimate: *e,
            })
            .collect();
        // Identity alignment (the known truth), so every number can be computed by hand.
        let e = errors_given_alignment(&pairs, &Sim3::identity(), 4);
        assert!((e.reference_path_length - 3.0).abs() < 1e-12);
        assert!((e.position_errors[2] - 0.3).abs() < 1e-12);
        assert!((e.ate_rmse - (0.09f64 / 4.0).sqrt()).abs() < 1e-12);
        assert!((e.ate_median - 0.0).abs() < 1e-12);
        assert!((e.rotation_errors_deg[2] - 10.0).abs() < 1e-9);
        // Relative rotations: pairs (1,2) and (2,3) are each off by 10°, (0,1) by 0: mean 20/3.
        assert!(
            (e.rot_mean_deg - 20.0 / 3.0).abs() < 1e-9,
            "{}",
            e.rot_mean_deg
        );
        // Relative translation error of pair (1,2): cam2_from_cam1 ref t = (-1,0,0);
        // est: R(10°)·(c1 - c2') with c1=(1,0,0), c2'=(2,0.3,0).
        let t12 = rot * Vector3::new(-1.0, -0.3, 0.0);
        let rte12 = (Vector3::new(-1.0, 0.0, 0.0) - t12).norm();
        // Pair (2,3): est cam3_from_cam2 = T3 * T2^-1, T3 = identity rotation at x=3, T2^-1 maps cam2 to world.
        let rel23 = estimate[3] * estimate[2].inverse();
        let rte23 = (Vector3::new(-1.0, 0.0, 0.0) - rel23.translation).norm();
        assert!((e.rte_mean - (0.0 + rte12 + rte23) / 3.0).abs() < 1e-12);
        assert!(rte12 > 0.1 && rte23 > 0.1);
        assert!((e.ate_fraction_of_path - e.ate_rmse / 3.0).abs() < 1e-15);
    }
}
