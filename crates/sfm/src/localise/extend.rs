//! Tracks through the localised frames: before the joint adjustment, each localised frame's
//! keypoints that observe no point are followed through the verified matches to the other
//! registered images' free keypoints, and the track either continues a point one of them
//! observes or becomes a new point (triangulated and checked as the mapper's new points are).
//! Localisation alone only attaches a frame to points the keyframes made; this lets the frames
//! between keyframes add structure of their own (tracks that a keyframe pair missed).

use std::collections::{BTreeMap, VecDeque};

use endosfm_colmap::{Reconstruction, TrackElement};
use endosfm_geometry::Rigid3;
use nalgebra::Vector3;
use serde::Serialize;

use crate::input::MapperInput;
use crate::triangulation::{triangulate_checked, TriangulationChecks};

/// A track is not followed past this many images (a bound on the search, far above the
/// tracks of a keyframe window).
const MAX_TRACK_IMAGES: usize = 64;

/// What [`extend_tracks`] added.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Extension {
    /// New points (each with at least two observations, one of them a localised frame's).
    pub new_points: usize,
    /// Observations of the new points.
    pub new_point_observations: usize,
    /// Localised frames' keypoints attached to an existing point they match.
    pub continued_observations: usize,
}

/// Follows the free keypoints of `images` (localised frames of `rec`) through `input`'s verified
/// matches; thresholds in pixels and degrees (the mapper's `tri_max_error`, `tri_min_angle`).
pub fn extend_tracks(
    rec: &mut Reconstruction,
    input: &MapperInput,
    images: &[u32],
    max_error_px: f64,
    min_angle_deg: f64,
) -> Extension {
    let mut ext = Extension::default();
    for &image_id in images {
        let Some(num_keypoints) = rec.image(image_id).map(|im| im.points2d.len()) else {
            continue;
        };
        for k in 0..num_keypoints as u32 {
            if observed(rec, image_id, k).is_some() {
                continue;
            }
            let (track, existing) = follow(rec, input, image_id, k);
            // A match to a point: the keypoint joins it when it reprojects within the limit.
            if let Some(pid) = existing.into_iter().find(|&pid| {
                let el = TrackElement {
                    image_id,
                    point2d_idx: k,
                };
                error_px(rec, pid, &el).is_some_and(|e| e <= max_error_px)
                    && !rec
                        .point3d(pid)
                        .is_some_and(|p| p.track.iter().any(|t| t.image_id == image_id))
            }) {
                let el = TrackElement {
                    image_id,
                    point2d_idx: k,
                };
                if rec.add_observation(pid, el).is_ok() {
                    ext.continued_observations += 1;
                }
                continue;
            }
            if track.len() < 2 {
                continue;
            }
            if let Some((xyz, track)) = triangulate(rec, &track, max_error_px, min_angle_deg) {
                let n = track.len();
                if rec.add_point3d(xyz, [128, 128, 128], track).is_ok() {
                    ext.new_points += 1;
                    ext.new_point_observations += n;
                }
            }
        }
    }
    ext
}

/// The point a keypoint observes.
fn observed(rec: &Reconstruction, image_id: u32, k: u32) -> Option<u64> {
    rec.image(image_id)?.points2d.get(k as usize)?.point3d_id
}

/// Reprojection error of a point in an image at a keypoint that may not observe it yet.
fn error_px(rec: &Reconstruction, pid: u64, el: &TrackElement) -> Option<f64> {
    let im = rec.image(el.image_id)?;
    let cam = rec.cameras.get(&im.camera_id)?;
    let uv = cam.project(&im.cam_from_world?.transform_point(&rec.point3d(pid)?.xyz))?;
    Some((uv - im.points2d.get(el.point2d_idx as usize)?.xy).norm())
}

/// The free keypoints of registered images reachable from (image, k) through verified matches
/// (one per image, the first reached in breadth-first order), and the points that the keypoint's
/// direct matches observe.
fn follow(
    rec: &Reconstruction,
    input: &MapperInput,
    image_id: u32,
    k: u32,
) -> (BTreeMap<u32, u32>, Vec<u64>) {
    let mut track = BTreeMap::from([(image_id, k)]);
    let mut existing = Vec::new();
    let mut queue = VecDeque::from([(image_id, k)]);
    while let Some((i, p)) = queue.pop_front() {
        for &(j, q) in input.graph.correspondences(i, p) {
            if track.contains_key(&j) || !rec.image(j).is_some_and(|im| im.is_registered()) {
                continue;
            }
            match observed(rec, j, q) {
                Some(pid) if i == image_id => existing.push(pid),
                Some(_) => {}
                None if track.len() < MAX_TRACK_IMAGES => {
                    track.insert(j, q);
                    queue.push_back((j, q));
                }
                None => {}
            }
        }
    }
    existing.sort_unstable();
    existing.dedup();
    (track, existing)
}

/// One observation of a track: the image's pose, the keypoint's bearing, the keypoint.
type View = (Rigid3, Vector3<f64>, TrackElement);

/// A new point from a track: triangulated, then every observation within the error limit kept
/// (at least two, wide enough), triangulated again on those.
fn triangulate(
    rec: &Reconstruction,
    track: &BTreeMap<u32, u32>,
    max_error_px: f64,
    min_angle_deg: f64,
) -> Option<(Vector3<f64>, Vec<TrackElement>)> {
    let mut views: Vec<View> = Vec::new();
    for (&image_id, &k) in track {
        let im = rec.image(image_id)?;
        let cam = rec.cameras.get(&im.camera_id)?;
        let Some(b) = cam.unproject(&im.points2d[k as usize].xy) else {
            continue;
        };
        let el = TrackElement {
            image_id,
            point2d_idx: k,
        };
        views.push((im.cam_from_world?, b, el));
    }
    // The pixel limit is checked below per view; the angular check would need one focal length.
    let checks = TriangulationChecks {
        min_angle: min_angle_deg.to_radians(),
        max_angular_error: f64::INFINITY,
    };
    let solve = |views: &[View]| {
        if views.len() < 2 {
            return None;
        }
        let poses: Vec<Rigid3> = views.iter().map(|v| v.0).collect();
        let bearings: Vec<Vector3<f64>> = views.iter().map(|v| v.1).collect();
        triangulate_checked(&poses, &bearings, &checks)
    };
    let x = solve(&views)?;
    let within = |x: &Vector3<f64>, v: &View| {
        let im = &rec.images()[&v.2.image_id];
        rec.cameras[&im.camera_id]
            .project(&v.0.transform_point(x))
            .is_some_and(|uv| {
                (uv - im.points2d[v.2.point2d_idx as usize].xy).norm() <= max_error_px
            })
    };
    let kept: Vec<_> = views.iter().filter(|v| within(&x, v)).cloned().collect();
    let x = if kept.len() == views.len() {
        x
    } else {
        solve(&kept)?
    };
    kept.iter()
        .all(|v| within(&x, v))
        .then(|| (x, kept.iter().map(|v| v.2).collect()))
}

#[cfg(test)]
mod tests {
    use endosfm_colmap::{Image, Point2D, Point3D};
    use endosfm_geometry::{Camera, CameraModelId};
    use nalgebra::{UnitQuaternion, Vector2};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn camera() -> Camera {
        Camera::new(
            CameraModelId::Pinhole,
            640,
            480,
            vec![400.0, 400.0, 320.0, 240.0],
        )
        .unwrap()
    }

    /// Image `i` of four: sideways motion, rays meet at several degrees.
    fn pose(i: u32) -> Rigid3 {
        let t = (i - 1) as f64;
        let rotation = UnitQuaternion::from_euler_angles(0.0, -0.01 * t, 0.0);
        Rigid3::new(rotation, -(rotation * Vector3::new(0.4 * t, 0.0, 0.05 * t)))
    }

    /// Keyframes 1 and 2 and localised frames 3 and 4 at their true poses; 100 points seen by
    /// all four (keypoint j of every image is point j). The keyframe pair matched only points
    /// 0..50, so the model has only those; frame 4 was attached to 0..40 of them. Frames 3 and 4
    /// are matched to both keyframes on every point, except that keyframe 1's keypoint 99 is
    /// matched to an extra keypoint of frame 3, a wrong match.
    fn scene() -> (Reconstruction, MapperInput, Vec<Vector3<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let cam = camera();
        let mut points = Vec::new();
        let mut keypoints: Vec<Vec<Vector2<f64>>> = vec![Vec::new(); 4];
        while points.len() < 100 {
            let p = Vector3::new(
                rng.random_range(-2.0..3.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(5.0..9.0),
            );
            let uvs: Option<Vec<Vector2<f64>>> = (1..=4)
                .map(|i| {
                    cam.project(&pose(i).transform_point(&p))
                        .filter(|uv| uv.x > 5.0 && uv.y > 5.0 && uv.x < 635.0 && uv.y < 475.0)
                })
                .collect();
            let Some(uvs) = uvs else { continue };
            points.push(p);
            for (k, uv) in keypoints.iter_mut().zip(uvs) {
                // As a database stores them.
                k.push(uv.cast::<f32>().cast::<f64>());
            }
        }
        keypoints[2].push(Vector2::new(100.0, 100.0));
        let mut input = MapperInput::new();
        input.add_camera(1, cam.clone(), true);
        let mut rec = Reconstruction::new();
        rec.add_camera(1, cam);
        for (i, kps) in keypoints.iter().enumerate() {
            let id = i as u32 + 1;
            let name = format!("frame_{id:06}.png");
            input.add_image(id, &name, 1, kps.clone()).unwrap();
            let pts = kps.iter().map(|uv| Point2D::new(uv.x, uv.y)).collect();
            rec.add_image(Image::new(id, 1, name, pts)).unwrap();
            rec.register_image(id, pose(id)).unwrap();
        }
        let all: Vec<(u32, u32)> = (0..100).map(|j| (j, j)).collect();
        input.add_pair(1, 2, &all[..50]).unwrap();
        // Keyframe 1's keypoint 99 is matched to frame 3's extra keypoint instead of its own.
        let mut wrong = all.clone();
        wrong[99] = (99, 100);
        for q in [3, 4] {
            for kf in [1, 2] {
                let matches = if (kf, q) == (1, 3) { &wrong } else { &all };
                input.add_pair(kf, q, matches).unwrap();
            }
        }
        for (j, p) in points.iter().enumerate().take(50) {
            let mut track = vec![(1, j as u32), (2, j as u32), (3, j as u32)];
            if j < 40 {
                track.push((4, j as u32));
            }
            let point = Point3D {
                xyz: *p,
                color: [0; 3],
                error: 0.0,
                track: track
                    .into_iter()
                    .map(|(image_id, point2d_idx)| TrackElement {
                        image_id,
                        point2d_idx,
                    })
                    .collect(),
            };
            rec.insert_point3d(j as u64 + 1, point).unwrap();
        }
        (rec, input, points)
    }

    #[test]
    fn free_keypoints_of_localised_frames_become_true_points_and_join_matched_points() {
        let (mut rec, input, truth) = scene();
        let before: BTreeMap<u64, Vector3<f64>> =
            rec.points3d().iter().map(|(&id, p)| (id, p.xyz)).collect();
        let ext = extend_tracks(&mut rec, &input, &[3, 4], 4.0, 1.5);
        rec.validate().unwrap();
        assert_eq!(
            ext,
            Extension {
                new_points: 50,
                new_point_observations: 200,
                continued_observations: 10,
            }
        );
        // Old points unmoved, frame 4 on all 50 of them; every new point at its true place,
        // seen by all four images at keypoint j.
        for (id, xyz) in &before {
            let p = rec.point3d(*id).unwrap();
            assert_eq!(p.xyz, *xyz);
            assert_eq!(p.track.len(), 4);
        }
        for (&id, p) in rec.points3d() {
            if before.contains_key(&id) {
                continue;
            }
            let j = p.track[0].point2d_idx as usize;
            assert!(j >= 50, "point {id} is keypoint {j}");
            assert!(p.track.iter().all(|t| t.point2d_idx as usize == j));
            assert_eq!(p.track.len(), 4);
            assert!(
                (p.xyz - truth[j]).norm() < 1e-4,
                "{}",
                (p.xyz - truth[j]).norm()
            );
        }
        // Frame 3's wrong match stays free: it reprojects far from keyframe 1's point.
        assert_eq!(rec.image(3).unwrap().points2d[100].point3d_id, None);
        // Nothing left to add: a second pass changes nothing.
        assert_eq!(
            extend_tracks(&mut rec, &input, &[3, 4], 4.0, 1.5),
            Extension::default()
        );
    }
}
