//! Rotation (radians) and position error helpers for evaluating segments against ground truth.

use std::collections::BTreeMap;

use endosfm_geometry::{Rigid3, Sim3};
use nalgebra::Vector3;

use super::Segment;

/// Compares `segment` with ground-truth poses (by image id): (median rotation error in
/// degrees after the best world rotation, RMS camera-centre error after a Umeyama Sim3 (ATE),
/// ground-truth path length), or None with fewer than three common images.
pub fn align_to_ground_truth(
    segment: &Segment,
    truth: &BTreeMap<u32, Rigid3>,
) -> Option<(f64, f64, f64)> {
    let ids: Vec<u32> = segment
        .images
        .keys()
        .copied()
        .filter(|id| truth.contains_key(id))
        .collect();
    if ids.len() < 3 {
        return None;
    }
    let src: Vec<Vector3<f64>> = ids
        .iter()
        .map(|id| segment.images[id].cam_from_world.center())
        .collect();
    let dst: Vec<Vector3<f64>> = ids.iter().map(|id| truth[id].center()).collect();
    let sim = Sim3::umeyama(&src, &dst, true)?;
    // Rotations are aligned on their own (chordal mean of G_i^-1 R_i): camera centres of a
    // nearly straight path leave the roll about the path axis undetermined.
    let q0 = truth[&ids[0]].rotation.inverse() * segment.images[&ids[0]].cam_from_world.rotation;
    let mut acc = nalgebra::Vector4::<f64>::zeros();
    for id in &ids {
        let q = truth[id].rotation.inverse() * segment.images[id].cam_from_world.rotation;
        let v = q.into_inner().coords;
        acc += if v.dot(&q0.into_inner().coords) < 0.0 {
            -v
        } else {
            v
        };
    }
    let world = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(acc));
    let mut rot_errors: Vec<f64> = ids
        .iter()
        .map(|id| {
            let r = segment.images[id].cam_from_world.rotation * world.inverse();
            r.angle_to(&truth[id].rotation).to_degrees()
        })
        .collect();
    rot_errors.sort_by(f64::total_cmp);
    let rms = (src
        .iter()
        .zip(&dst)
        .map(|(s, d)| (sim.transform_point(s) - d).norm_squared())
        .sum::<f64>()
        / src.len() as f64)
        .sqrt();
    let mut sorted = ids.clone();
    sorted.sort_unstable();
    let path: f64 = sorted
        .windows(2)
        .map(|w| (truth[&w[1]].center() - truth[&w[0]].center()).norm())
        .sum();
    Some((rot_errors[rot_errors.len() / 2], rms, path))
}
