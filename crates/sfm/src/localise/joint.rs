//! Joint refinement of a model after localisation: keyframes and localised frames refined
//! together over the model's points, so that the localised frames' observations constrain the
//! structure they were posed against (the mapper's last global refinement, run once more).
//!
//! One global bundle adjustment of every registered image and point (the mapper's soft-L1 loss
//! and tight tolerance; intrinsics held as the mapper left them), then the mapper's filter
//! (observations over the error limit, points whose widest pair of rays is under the angle
//! limit), and a second adjustment when the filter removed more than 1 % of the observations,
//! the mapper's rule for another pass.

use std::collections::BTreeSet;
use std::time::Instant;

use endosfm_colmap::{Reconstruction, TrackElement};
use serde::Serialize;

use crate::bundle_adjustment::{
    solve, BaError, BaOptions, BaSelection, BaSummary, Gauge, LossFunction, ReconstructionProblem,
    SolverOptions,
};
use crate::input::MapperInput;
use crate::triangulation::any_angle_at_least;

use super::extend::{extend_tracks, Extension};

/// Settings of [`refine_jointly`] (the mapper's defaults).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointOptions {
    /// Observations whose reprojection error after the adjustment exceeds this are removed
    /// (pixels; the mapper's `filter_max_reproj_error`).
    pub max_error_px: f64,
    /// Points whose widest pair of observing rays is narrower than this are removed (degrees;
    /// the mapper's `filter_min_tri_angle`).
    pub min_tri_angle_deg: f64,
    /// LM iterations of each adjustment (the mapper's `ba_global_max_iterations`).
    pub max_iterations: usize,
    /// Before the adjustment, follow the localised frames' free keypoints through their
    /// verified matches into new points and longer tracks ([`extend_tracks`]; new points are
    /// checked against `max_error_px` and `min_tri_angle_deg`, as the mapper's).
    pub extend_tracks: bool,
}

impl Default for JointOptions {
    fn default() -> Self {
        Self {
            max_error_px: 4.0,
            min_tri_angle_deg: 1.5,
            max_iterations: 50,
            extend_tracks: true,
        }
    }
}

/// What [`refine_jointly`] did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointReport {
    /// Registered images refined.
    pub images: usize,
    /// Observations in the first adjustment.
    pub observations: usize,
    /// Bundle adjustments run (1 or 2).
    pub adjustments: usize,
    /// LM iterations of all adjustments.
    pub iterations: usize,
    /// RMS reprojection error before the first adjustment (pixels, robust cost as RMS).
    pub initial_rms_px: f64,
    /// RMS reprojection error after the last adjustment.
    pub final_rms_px: f64,
    /// Observations the filter removed (over the error limit, or of deleted points).
    pub removed_observations: usize,
    /// Points the filter deleted (too few observations left, or too narrow).
    pub removed_points: usize,
    /// What the tracks through the localised frames added before the adjustment.
    pub extension: Extension,
    /// Wall time (seconds).
    pub seconds: f64,
}

/// Refines every registered image and point of `rec` together, filters, and refines again
/// when the filter changed more than 1 % of the observations. Intrinsics stay constant.
/// `localised`: the images localised into `rec`, whose tracks are extended first (`input`'s
/// verified matches; see [`JointOptions::extend_tracks`]).
pub fn refine_jointly(
    rec: &mut Reconstruction,
    input: &MapperInput,
    localised: &[u32],
    options: &JointOptions,
) -> Result<JointReport, BaError> {
    let t0 = Instant::now();
    let extension = if options.extend_tracks {
        extend_tracks(
            rec,
            input,
            localised,
            options.max_error_px,
            options.min_tri_angle_deg,
        )
    } else {
        Extension::default()
    };
    let first = adjust(rec, options)?;
    let points_before = rec.points3d().len();
    let removed_observations = filter(rec, options);
    let removed_points = points_before - rec.points3d().len();
    let mut report = JointReport {
        images: rec.num_registered_images(),
        observations: first.num_observations,
        adjustments: 1,
        iterations: first.iterations,
        initial_rms_px: BaSummary::rms(first.initial_cost, first.num_observations),
        final_rms_px: BaSummary::rms(first.final_cost, first.num_observations),
        removed_observations,
        removed_points,
        extension,
        seconds: 0.0,
    };
    if removed_observations > first.num_observations / 100 {
        let second = adjust(rec, options)?;
        report.adjustments = 2;
        report.iterations += second.iterations;
        report.final_rms_px = BaSummary::rms(second.final_cost, second.num_observations);
    }
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// One global adjustment of poses and points, cameras constant, written back into `rec`.
fn adjust(rec: &mut Reconstruction, options: &JointOptions) -> Result<BaSummary, BaError> {
    let mut rp = ReconstructionProblem::new(rec);
    let mut selection = BaSelection::global(&rp.problem);
    selection.constant_cameras.fill(true);
    let ba = BaOptions {
        refine_focal_length: false,
        refine_principal_point: false,
        refine_extra_params: false,
        refine_poses: true,
        refine_points: true,
        loss: LossFunction::SoftL1 { scale: 1.0 },
        gauge: Gauge::TwoImages,
        solver: SolverOptions {
            max_num_iterations: options.max_iterations,
            ..Default::default()
        },
    };
    let summary = solve(&mut rp.problem, &selection, &ba)?;
    rp.write_back(rec);
    Ok(summary)
}

/// The mapper's filter on a `Reconstruction`: per point, the observations over the error limit
/// go; a point left with fewer than two, or whose remaining rays are all narrower than the angle
/// limit, goes whole. Returns the removed observations.
fn filter(rec: &mut Reconstruction, options: &JointOptions) -> usize {
    let min_angle = options.min_tri_angle_deg.to_radians();
    let mut bad_observations: Vec<TrackElement> = Vec::new();
    let mut bad_points: BTreeSet<u64> = BTreeSet::new();
    let mut centers = Vec::new();
    for (&pid, p) in rec.points3d() {
        centers.clear();
        let first_bad = bad_observations.len();
        for el in &p.track {
            match rec.reprojection_error(pid, el) {
                Some(e) if e <= options.max_error_px => {
                    if let Some(c) = rec.image(el.image_id).and_then(|im| im.projection_center()) {
                        centers.push(c);
                    }
                }
                _ => bad_observations.push(*el),
            }
        }
        if centers.len() < 2 || !any_angle_at_least(&centers, &p.xyz, min_angle) {
            bad_observations.truncate(first_bad);
            bad_points.insert(pid);
        }
    }
    let mut removed = 0;
    for pid in bad_points {
        if let Ok(p) = rec.delete_point3d(pid) {
            removed += p.track.len();
        }
    }
    for el in bad_observations {
        let Some(pid) = rec
            .image(el.image_id)
            .and_then(|im| im.points2d.get(el.point2d_idx as usize))
            .and_then(|p| p.point3d_id)
        else {
            continue;
        };
        // Removing the last but one observation deletes the point (COLMAP's rule), and with
        // it the other observation.
        let track = rec.point3d(pid).map_or(0, |p| p.track.len());
        if rec.remove_observation(el.image_id, el.point2d_idx).is_ok() {
            removed += if track <= 2 { track } else { 1 };
        }
    }
    if removed > 0 {
        rec.update_point_errors();
    }
    removed
}

#[cfg(test)]
mod tests {
    use endosfm_colmap::{Image, Point2D, Point3D};
    use endosfm_geometry::{Camera, CameraModelId, Rigid3};
    use nalgebra::{Unit, UnitQuaternion, Vector2, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::localise::refine_pose_only;

    const IMAGES: u32 = 8;

    fn camera() -> Camera {
        Camera::new(
            CameraModelId::Pinhole,
            640,
            480,
            vec![400.0, 400.0, 320.0, 240.0],
        )
        .unwrap()
    }

    /// Image `i` (1-based) of a camera moving sideways and forward with a slow turn (rays
    /// meet at 3° and more: every point passes the 1.5° filter).
    fn true_pose(i: u32) -> Rigid3 {
        let t = (i - 1) as f64;
        let rotation = UnitQuaternion::from_euler_angles(0.004 * t, -0.006 * t, 0.002 * t);
        let center = Vector3::new(0.3 * t, -0.05 * t, 0.1 * t);
        Rigid3::new(rotation, -(rotation * center))
    }

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        // Sum of four uniforms scaled to about unit variance: enough for a test's noise.
        (0..4).map(|_| rng.random::<f64>() - 0.5).sum::<f64>() * 1.73
    }

    /// The truth and a model of it as a keyframe map with localised frames would be: images 1
    /// and 2 at their true poses (they hold the gauge), images 3.. off by `pose_noise` (degrees,
    /// metres of centre), points off by `point_noise` (metres, at 6-12 m), keypoints the true
    /// projections plus `pixel_noise`. Point j is keypoint j of every image.
    struct Scene {
        poses: Vec<Rigid3>,
        points: Vec<Vector3<f64>>,
        model_poses: Vec<Rigid3>,
        model_points: Vec<Vector3<f64>>,
        keypoints: Vec<Vec<Vector2<f64>>>,
        tracks: Vec<Vec<(u32, u32)>>,
    }

    fn scene(n: usize, pixel_noise: f64, pose_noise: (f64, f64), point_noise: f64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let cam = camera();
        let poses: Vec<Rigid3> = (1..=IMAGES).map(true_pose).collect();
        let mut points = Vec::new();
        let mut keypoints: Vec<Vec<Vector2<f64>>> = vec![Vec::new(); IMAGES as usize];
        while points.len() < n {
            let p = Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(6.0..12.0),
            );
            let uvs: Option<Vec<Vector2<f64>>> = poses
                .iter()
                .map(|c| {
                    cam.project(&c.transform_point(&p))
                        .filter(|uv| uv.x > 5.0 && uv.y > 5.0 && uv.x < 635.0 && uv.y < 475.0)
                })
                .collect();
            let Some(uvs) = uvs else { continue };
            points.push(p);
            for (k, uv) in keypoints.iter_mut().zip(uvs) {
                k.push(uv + Vector2::new(gauss(&mut rng), gauss(&mut rng)) * pixel_noise);
            }
        }
        let model_poses = poses
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                if i < 2 {
                    return *pose;
                }
                let axis = Unit::new_normalize(Vector3::new(
                    gauss(&mut rng),
                    gauss(&mut rng),
                    gauss(&mut rng),
                ));
                let turn = UnitQuaternion::from_axis_angle(&axis, pose_noise.0.to_radians());
                let shift = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng))
                    .normalize()
                    * pose_noise.1;
                let rotation = turn * pose.rotation;
                Rigid3::new(rotation, -(rotation * (pose.center() + shift)))
            })
            .collect();
        let model_points = points
            .iter()
            .map(|p| {
                p + Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * point_noise
            })
            .collect();
        let tracks = (0..n as u32)
            .map(|j| (1..=IMAGES).map(|id| (id, j)).collect())
            .collect();
        Scene {
            poses,
            points,
            model_poses,
            model_points,
            keypoints,
            tracks,
        }
    }

    impl Scene {
        fn model(&self) -> Reconstruction {
            let mut model = Reconstruction::new();
            model.add_camera(1, camera());
            for (i, kps) in self.keypoints.iter().enumerate() {
                let id = i as u32 + 1;
                let pts = kps.iter().map(|uv| Point2D::new(uv.x, uv.y)).collect();
                model
                    .add_image(Image::new(id, 1, format!("frame_{id:06}.png"), pts))
                    .unwrap();
                model.register_image(id, self.model_poses[i]).unwrap();
            }
            for (j, (xyz, track)) in self.model_points.iter().zip(&self.tracks).enumerate() {
                let track = track
                    .iter()
                    .map(|&(image_id, point2d_idx)| TrackElement {
                        image_id,
                        point2d_idx,
                    })
                    .collect();
                let point = Point3D {
                    xyz: *xyz,
                    color: [0; 3],
                    error: 0.0,
                    track,
                };
                model.insert_point3d(j as u64 + 1, point).unwrap();
            }
            model
        }

        /// Mean rotation error (degrees) of images 3.. and mean error of the true points.
        fn errors(&self, rec: &Reconstruction) -> (f64, f64) {
            let rot: f64 = (3..=IMAGES)
                .map(|id| {
                    let pose = rec.image(id).unwrap().cam_from_world.unwrap();
                    rotation_error_deg(&pose, &self.poses[id as usize - 1])
                })
                .sum::<f64>()
                / (IMAGES - 2) as f64;
            let pts: Vec<f64> = rec
                .points3d()
                .iter()
                .filter_map(|(&pid, p)| Some((p.xyz - self.points.get(pid as usize - 1)?).norm()))
                .collect();
            (rot, pts.iter().sum::<f64>() / pts.len() as f64)
        }
    }

    fn rotation_error_deg(a: &Rigid3, b: &Rigid3) -> f64 {
        (a.rotation.inverse() * b.rotation).angle().to_degrees()
    }

    #[test]
    fn localised_poses_and_points_move_to_the_truth_beyond_what_localisation_reaches() {
        // A map whose points are off by 2 cm, frames posed 0.3° and 2 cm off, 0.1 px noise.
        let s = scene(300, 0.1, (0.3, 0.02), 0.02);
        let model = s.model();
        let (rot_before, pts_before) = s.errors(&model);
        assert!(rot_before > 0.29, "{rot_before}");

        // Localisation alone: each frame's motion-only refinement against the map's points.
        let localised: Vec<f64> = (3..=IMAGES)
            .map(|id| {
                let im = model.image(id).unwrap();
                let obs: Vec<(Vector3<f64>, Vector2<f64>)> = im
                    .points2d
                    .iter()
                    .map(|p| (model.point3d(p.point3d_id.unwrap()).unwrap().xyz, p.xy))
                    .collect();
                let pose = refine_pose_only(&camera(), im.cam_from_world.unwrap(), &obs, 1.0);
                rotation_error_deg(&pose, &s.poses[id as usize - 1])
            })
            .collect();
        let rot_localised = localised.iter().sum::<f64>() / localised.len() as f64;

        let mut rec = model.clone();
        let report =
            refine_jointly(&mut rec, &MapperInput::new(), &[], &JointOptions::default()).unwrap();
        rec.validate().unwrap();
        let (rot_after, pts_after) = s.errors(&rec);
        assert_eq!(report.images, IMAGES as usize);
        assert_eq!(report.observations, 300 * IMAGES as usize);
        assert_eq!((report.removed_observations, report.removed_points), (0, 0));
        assert_eq!(report.adjustments, 1);
        assert!(report.final_rms_px < report.initial_rms_px, "{report:?}");
        assert!(
            rot_after < 0.02 && rot_after < rot_localised / 2.0,
            "rotation error {rot_before:.4}° posed, {rot_localised:.4}° localised, {rot_after:.4}° jointly refined"
        );
        assert!(
            pts_after < pts_before / 3.0,
            "rotation error {rot_before:.4}° posed, {rot_localised:.4}° localised, {rot_after:.4}° jointly refined; point error {pts_before:.4} -> {pts_after:.4}"
        );
        // Deterministic: the same model twice gives the same result, bit for bit.
        let mut again = model.clone();
        refine_jointly(
            &mut again,
            &MapperInput::new(),
            &[],
            &JointOptions::default(),
        )
        .unwrap();
        assert_eq!(again, rec);
    }

    #[test]
    fn the_filter_removes_bad_observations_and_narrow_points_and_keeps_the_rest() {
        let mut s = scene(200, 0.2, (0.1, 0.01), 0.01);
        // 10 keypoints of image 5 moved 30 px: over the 4 px limit after the adjustment.
        let moved: Vec<u32> = (0..10).map(|k| k * 13).collect();
        for &k in &moved {
            s.keypoints[4][k as usize].x += 30.0;
        }
        // A point 2 km away, seen by images 1 and 2 on keypoints of their own: its rays meet
        // under 0.01°, far below the 1.5° limit.
        let far = Vector3::new(0.0, 0.0, 2000.0);
        let mut track = Vec::new();
        for id in [1u32, 2] {
            let uv = camera()
                .project(&true_pose(id).transform_point(&far))
                .unwrap();
            let kps = &mut s.keypoints[id as usize - 1];
            kps.push(uv);
            track.push((id, kps.len() as u32 - 1));
        }
        s.model_points.push(far);
        s.tracks.push(track);
        let mut rec = s.model();
        let observations = rec.num_observations();

        let report =
            refine_jointly(&mut rec, &MapperInput::new(), &[], &JointOptions::default()).unwrap();
        rec.validate().unwrap();
        assert_eq!(report.removed_points, 1, "{report:?}");
        assert!(rec.point3d(201).is_none(), "the far point is gone");
        assert_eq!(report.removed_observations, moved.len() + 2, "{report:?}");
        assert_eq!(rec.num_observations(), observations - moved.len() - 2);
        for (k, p) in rec.image(5).unwrap().points2d.iter().enumerate() {
            let kept = p.point3d_id.is_some();
            assert_eq!(kept, !moved.contains(&(k as u32)), "image 5 keypoint {k}");
        }
        // 12 of 1,602 observations: under 1 %, so one adjustment, and the poses are right.
        assert_eq!(report.adjustments, 1);
        let (rot, _) = s.errors(&rec);
        assert!(rot < 0.02, "{rot}");
        // The kept points' stored errors are their tracks' mean errors after the filter.
        for (&pid, p) in rec.points3d() {
            let e: Vec<f64> = p
                .track
                .iter()
                .map(|el| rec.reprojection_error(pid, el).unwrap())
                .collect();
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            assert!((p.error - mean).abs() < 1e-9 && e.iter().all(|&x| x <= 4.0));
        }
    }
}
