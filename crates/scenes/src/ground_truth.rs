//! Ground-truth 3D points and their true tracks.
//!
//! Candidate points are fixed to the tissue: a jittered grid in (s, θ) on the wall mesh (the
//! rendered triangles themselves). A point is observed in a frame when it projects into the image
//! circle, faces the camera, is nearer than `max_depth_mm`, and the renderer's ray from the camera
//! centre toward it hits the wall first at the point itself (no fold in front). The recorded
//! 2D position is the camera model's projection of the point; the same ray, unprojected from that
//! position, reaches the point (tests check both to 0.01 px).
//!
//! With deformation the point moves with the tissue: observations use its position at each
//! frame's time, and the model stores its position at t = 0 (so GT reprojection errors then
//! measure the deformation, by design).

use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;

use crate::noise;
use crate::render::{Frame, Scene};
use crate::tube::Mesh;

/// One observation of a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Frame index.
    pub frame: usize,
    /// Pixel position (COLMAP convention: the top-left pixel's centre is (0.5, 0.5)).
    pub uv: [f64; 2],
}

/// A ground-truth 3D point with its track.
#[derive(Debug, Clone)]
pub struct TrackedPoint {
    /// Position (mm) at t = 0.
    pub xyz: Vector3<f64>,
    /// Tissue coordinates (arc length mm, angle rad).
    pub s: f64,
    /// See `s`.
    pub theta: f64,
    /// sRGB colour of the tissue albedo.
    pub color: [u8; 3],
    /// Observations in frame order.
    pub track: Vec<Observation>,
}

/// All ground-truth points with at least the minimum track length.
#[derive(Debug, Clone, Default)]
pub struct GroundTruth {
    /// The points, each with its track.
    pub points: Vec<TrackedPoint>,
}

/// Collects observations frame by frame.
pub struct GroundTruthBuilder {
    /// Candidates sorted by s: (s, θ).
    candidates: Vec<(f64, f64)>,
    tracks: Vec<Vec<Observation>>,
    max_depth: f64,
}

impl GroundTruthBuilder {
    /// Candidate points over the whole wall of `scene`.
    pub fn new(scene: &Scene) -> GroundTruthBuilder {
        let gt = &scene.spec.ground_truth;
        let sp = gt.point_spacing_mm;
        let len = scene.tube.centerline.length();
        let around = ((std::f64::consts::TAU * scene.tube.r0 / sp).round() as i32).max(3);
        let seed = (scene.spec.seed as u32) ^ 0x9d;
        let mut candidates = Vec::new();
        let n_s = (len / sp).floor() as i32;
        for a in 0..n_s {
            for b in 0..around {
                let ja = noise::unit(noise::hash3(a, b, 1, seed)) - 0.5;
                let jb = noise::unit(noise::hash3(a, b, 2, seed)) - 0.5;
                let s = (a as f64 + 0.5 + 0.7 * ja) * sp;
                let th = (b as f64 + 0.5 + 0.7 * jb) / around as f64 * std::f64::consts::TAU;
                if s > 0.0 && s < len {
                    candidates.push((s, th));
                }
            }
        }
        candidates.sort_by(|x, y| x.0.total_cmp(&y.0));
        let n = candidates.len();
        GroundTruthBuilder {
            candidates,
            tracks: vec![Vec::new(); n],
            max_depth: gt.max_depth_mm,
        }
    }

    /// Records the candidates visible in a rendered frame.
    pub fn observe(&mut self, scene: &Scene, frame: &Frame) {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &s in frame.surface_s.iter().filter(|s| s.is_finite()) {
            lo = lo.min(s as f64);
            hi = hi.max(s as f64);
        }
        if lo > hi {
            return;
        }
        let mesh = scene.mesh_at(frame.time);
        let a = self.candidates.partition_point(|c| c.0 < lo - 1.0);
        let b = self.candidates.partition_point(|c| c.0 <= hi + 1.0);
        let obs: Vec<(usize, [f64; 2])> = (a..b)
            .into_par_iter()
            .filter_map(|i| {
                let (s, th) = self.candidates[i];
                observe_point(scene, &mesh, frame, s, th, self.max_depth).map(|uv| (i, uv))
            })
            .collect();
        for (i, uv) in obs {
            self.tracks[i].push(Observation {
                frame: frame.index,
                uv,
            });
        }
    }

    /// The points seen at least `min_track_length` times.
    pub fn finish(self, scene: &Scene) -> GroundTruth {
        let min_len = scene.spec.ground_truth.min_track_length.max(1);
        let mesh0 = scene.mesh_at(0.0);
        let points = self
            .candidates
            .iter()
            .zip(self.tracks)
            .filter(|(_, t)| t.len() >= min_len)
            .filter_map(|(&(s, theta), track)| {
                let xyz = mesh0.point_at(s, theta)?;
                let a = scene.material.sample(s, theta, 0.3).albedo;
                let enc = |x: f64| (x.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
                Some(TrackedPoint {
                    xyz,
                    s,
                    theta,
                    color: [enc(a[0]), enc(a[1]), enc(a[2])],
                    track,
                })
            })
            .collect();
        GroundTruth { points }
    }
}

/// Where the tissue point (s, θ) is seen in `frame`, if it is.
pub fn observe_point(
    scene: &Scene,
    mesh: &Mesh,
    frame: &Frame,
    s: f64,
    theta: f64,
    max_depth: f64,
) -> Option<[f64; 2]> {
    let x = mesh.point_at(s, theta)?;
    let pose = &frame.cam_from_world;
    let pc = pose.transform_point(&x);
    if pc.z <= 1e-3 || pc.z > max_depth {
        return None;
    }
    let uv = scene.camera.project(&pc)?;
    let (w, h) = (scene.camera.width as f64, scene.camera.height as f64);
    if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x < w && uv.y < h && scene.in_mask(uv.x, uv.y)) {
        return None;
    }
    let c = pose.center();
    let dist = (x - c).norm();
    let dir = (x - c) / dist;
    let hit = mesh.intersect(&c, &dir, 1e-6)?;
    if (hit.t - dist).abs() > 1e-6 * (1.0 + dist) {
        return None; // occluded (a fold in front) or on the far side
    }
    if hit.face_normal.dot(&dir) > -0.1 {
        return None; // grazing or back-facing: not a trackable view
    }
    // The renderer's ray through the recorded position must reach the same point.
    let bearing = scene.camera.unproject(&Vector2::new(uv.x, uv.y))?;
    let ray = pose.rotation.inverse() * bearing;
    if (ray - dir).norm() > 1e-6 {
        return None;
    }
    Some([uv.x, uv.y])
}
