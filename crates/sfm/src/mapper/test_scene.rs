//! Small synthetic scenes with exact ground truth for the step tests: one pinhole camera, known
//! poses and points, keypoints that are the exact projections (stored as f32, as a database's)
//! and matches by point identity.

use std::collections::BTreeMap;

use endosfm_geometry::{Camera, CameraModelId, Rigid3, Sim3};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Run, Segment};
use crate::input::MapperInput;

/// Focal length of the scene's camera (pixels); the image is 640 x 480.
pub(super) const FOCAL: f64 = 500.0;

/// A scene: images at known poses observing known points.
pub(super) struct Scene {
    /// Cameras, images and the pairs added so far.
    pub(super) input: MapperInput,
    /// True cam_from_world per image.
    pub(super) poses: BTreeMap<u32, Rigid3>,
    /// True world points.
    pub(super) points: Vec<Vector3<f64>>,
    /// Per image, per keypoint: the index of the point it observes.
    pub(super) kp_point: BTreeMap<u32, Vec<usize>>,
}

/// The pose of a camera at `center` with rotation `rotation` (cam_from_world).
pub(super) fn camera_at(center: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Rigid3 {
    Rigid3::new(rotation, -(rotation * center))
}

/// A small rotation about the axis (x, y, z) by `deg` degrees.
pub(super) fn rot(x: f64, y: f64, z: f64, deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vector3::new(x, y, z)),
        deg.to_radians(),
    )
}

/// `n` points, uniform in the box `lo..hi`, from `seed`.
pub(super) fn box_points(n: usize, lo: [f64; 3], hi: [f64; 3], seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            Vector3::new(
                rng.random_range(lo[0]..hi[0]),
                rng.random_range(lo[1]..hi[1]),
                rng.random_range(lo[2]..hi[2]),
            )
        })
        .collect()
}

impl Scene {
    /// Images `poses` (ids and cam_from_world) of `points`; each image gets one keypoint per
    /// point that projects into it, in point order. No pairs yet.
    pub(super) fn new(poses: &[(u32, Rigid3)], points: Vec<Vector3<f64>>) -> Scene {
        let camera = Camera::new(
            CameraModelId::Pinhole,
            640,
            480,
            vec![FOCAL, FOCAL, 320.0, 240.0],
        )
        .expect("valid camera");
        let mut input = MapperInput::new();
        input.add_camera(1, camera.clone(), true);
        let mut kp_point = BTreeMap::new();
        for &(id, pose) in poses {
            let mut kps: Vec<Vector2<f64>> = Vec::new();
            let mut owners = Vec::new();
            for (k, x) in points.iter().enumerate() {
                let p = pose.transform_point(x);
                if p.z <= 0.0 {
                    continue;
                }
                if let Some(uv) = camera.project(&p) {
                    if uv.x > 1.0 && uv.y > 1.0 && uv.x < 639.0 && uv.y < 479.0 {
                        kps.push(uv);
                        owners.push(k);
                    }
                }
            }
            input
                .add_image(id, &format!("frame_{id:06}.png"), 1, kps)
                .expect("camera exists");
            kp_point.insert(id, owners);
        }
        Scene {
            input,
            poses: poses.iter().copied().collect(),
            points,
            kp_point,
        }
    }

    /// The keypoint of image `image` that observes point `point`, if any.
    pub(super) fn keypoint(&self, image: u32, point: usize) -> Option<u32> {
        self.kp_point[&image]
            .binary_search(&point)
            .ok()
            .map(|k| k as u32)
    }

    /// Matches `a`-`b` for every point both see and `keep` accepts; returns their number.
    pub(super) fn add_pair(&mut self, a: u32, b: u32, keep: impl Fn(usize) -> bool) -> usize {
        let matches: Vec<(u32, u32)> = (0..self.points.len())
            .filter(|&k| keep(k))
            .filter_map(|k| Some((self.keypoint(a, k)?, self.keypoint(b, k)?)))
            .collect();
        self.input.add_pair(a, b, &matches).expect("valid matches");
        matches.len()
    }

    /// A segment of `images` at their true poses mapped by `world` (new world from true world),
    /// with one point per true point seen by at least two of them (tracks of every image that
    /// sees it).
    pub(super) fn segment(&self, run: &mut Run<'_>, images: &[u32], world: &Sim3) -> Segment {
        let mut seg = Segment {
            cameras: run.cameras.clone(),
            ..Default::default()
        };
        for id in images {
            run.add_image(&mut seg, *id, world.transform_pose(&self.poses[id]));
        }
        for (k, x) in self.points.iter().enumerate() {
            let track: Vec<(u32, u32)> = images
                .iter()
                .filter_map(|&id| Some((id, self.keypoint(id, k)?)))
                .collect();
            if track.len() >= 2 {
                run.create_point(&mut seg, world.transform_point(x), track);
            }
        }
        seg
    }

    /// The true point a segment point's first observation sees.
    pub(super) fn truth_of(&self, obs: (u32, u32)) -> Vector3<f64> {
        self.points[self.kp_point[&obs.0][obs.1 as usize]]
    }
}
