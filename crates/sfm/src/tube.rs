//! Synthetic colonoscopy-like mapping problems with exact ground truth: a camera moving forward
//! along a gently curving tube, points on the tube wall, keypoints from exact projections plus
//! seeded noise, verified matches between frames that see the same points. Used by the mapper's
//! tests and benchmark; the same problem can be written to a COLMAP database.

use std::collections::BTreeMap;

use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::input::MapperInput;

/// Parameters of a tube problem.
#[derive(Debug, Clone)]
pub struct TubeSpec {
    /// Number of frames.
    pub num_frames: usize,
    /// Forward step per frame (tube radius is 1).
    pub step: f64,
    /// Number of wall points.
    pub num_points: usize,
    /// Gaussian-like keypoint noise (pixels, sum of uniforms).
    pub noise_px: f64,
    /// Matches are made between frames at most this far apart.
    pub match_window: usize,
    /// Fraction of wrong matches added per pair.
    pub outlier_ratio: f64,
    /// Camera model: Pinhole or OpenCvFisheye.
    pub fisheye: bool,
    /// Seed.
    pub seed: u64,
}

impl Default for TubeSpec {
    fn default() -> Self {
        Self {
            num_frames: 40,
            step: 0.08,
            num_points: 6000,
            noise_px: 0.5,
            match_window: 6,
            outlier_ratio: 0.05,
            fisheye: false,
            seed: 0,
        }
    }
}

/// A generated problem.
#[derive(Debug, Clone)]
pub struct TubeProblem {
    /// The camera (calibrated).
    pub camera: Camera,
    /// Ground-truth cam_from_world by image id (1-based ids, frame order).
    pub poses: BTreeMap<u32, Rigid3>,
    /// Ground-truth wall points.
    pub points: Vec<Vector3<f64>>,
    /// Per image: keypoints and the ground-truth point index of each (None for clutter).
    pub keypoints: BTreeMap<u32, Vec<(Vector2<f64>, Option<usize>)>>,
    /// Verified matches per pair (id1 < id2).
    pub matches: BTreeMap<(u32, u32), Vec<(u32, u32)>>,
}

fn centerline(s: f64) -> Vector3<f64> {
    Vector3::new(0.3 * (0.7 * s).sin(), 0.2 * (0.5 * s).cos() - 0.2, s)
}

/// Generates the problem.
pub fn generate(spec: &TubeSpec) -> TubeProblem {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let (w, h) = (640u64, 480u64);
    let camera = if spec.fisheye {
        Camera::new(
            CameraModelId::OpenCvFisheye,
            w,
            h,
            vec![260.0, 260.0, 320.0, 240.0, -0.02, 0.003, 0.0, 0.0],
        )
        .expect("valid fisheye")
    } else {
        Camera::new(
            CameraModelId::Pinhole,
            w,
            h,
            vec![400.0, 400.0, 320.0, 240.0],
        )
        .expect("valid")
    };
    let length = spec.step * spec.num_frames as f64;
    let mut points = Vec::with_capacity(spec.num_points);
    for _ in 0..spec.num_points {
        let s = rng.random_range(-0.2..length + 3.0);
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let r = 1.0 + 0.15 * (3.0 * a + s).sin() + rng.random_range(-0.05..0.05);
        points.push(centerline(s) + Vector3::new(r * a.cos(), r * a.sin(), 0.0));
    }
    let mut poses = BTreeMap::new();
    let mut keypoints = BTreeMap::new();
    let mut point_to_kp: Vec<BTreeMap<u32, u32>> = vec![BTreeMap::new(); points.len()];
    for f in 0..spec.num_frames {
        let id = f as u32 + 1;
        let s = f as f64 * spec.step;
        let c = centerline(s);
        let forward = (centerline(s + 0.05) - centerline(s - 0.05)).normalize();
        // Look slightly off-axis and roll slowly, as a scope does.
        let dir = (forward + Vector3::new(0.1 * (0.3 * s).sin(), 0.08, 0.0)).normalize();
        let up = Vector3::new((0.2 * s).sin(), 1.0, 0.0).normalize();
        // cam_from_world rotation: rows are the camera axes in world coordinates.
        let z = dir;
        let x = up.cross(&z).normalize();
        let y = z.cross(&x);
        let rot = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[
            x.transpose(),
            y.transpose(),
            z.transpose(),
        ]));
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        let pose = Rigid3::new(q, -(q * c));
        let mut kps = Vec::new();
        for (k, p) in points.iter().enumerate() {
            let pc = pose.transform_point(p);
            if pc.z < 0.05 || pc.norm() > 4.0 {
                continue;
            }
            if spec.fisheye {
                // Half field of view of 80 degrees.
                if pc.z / pc.norm() < 80f64.to_radians().cos() {
                    continue;
                }
            }
            let Some(uv) = camera.project(&pc) else {
                continue;
            };
            if uv.x < 1.0 || uv.y < 1.0 || uv.x > w as f64 - 1.0 || uv.y > h as f64 - 1.0 {
                continue;
            }
            let noise = Vector2::new(
                (0..4).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>() * 0.5,
                (0..4).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>() * 0.5,
            ) * spec.noise_px;
            point_to_kp[k].insert(id, kps.len() as u32);
            kps.push((uv + noise, Some(k)));
        }
        // Clutter keypoints without a true point.
        for _ in 0..kps.len() / 10 {
            kps.push((
                Vector2::new(
                    rng.random_range(0.5..w as f64),
                    rng.random_range(0.5..h as f64),
                ),
                None,
            ));
        }
        poses.insert(id, pose);
        keypoints.insert(id, kps);
    }
    let mut matches: BTreeMap<(u32, u32), Vec<(u32, u32)>> = BTreeMap::new();
    for map in &point_to_kp {
        let obs: Vec<(u32, u32)> = map.iter().map(|(&a, &b)| (a, b)).collect();
        for i in 0..obs.len() {
            for j in i + 1..obs.len() {
                if (obs[j].0 - obs[i].0) as usize <= spec.match_window {
                    matches
                        .entry((obs[i].0, obs[j].0))
                        .or_default()
                        .push((obs[i].1, obs[j].1));
                }
            }
        }
    }
    for ((a, b), m) in matches.iter_mut() {
        let na = keypoints[a].len() as u32;
        let nb = keypoints[b].len() as u32;
        let n_out = (m.len() as f64 * spec.outlier_ratio) as usize;
        for _ in 0..n_out {
            m.push((rng.random_range(0..na), rng.random_range(0..nb)));
        }
        m.sort_unstable();
        m.dedup_by_key(|x| x.0);
    }
    matches.retain(|_, m| m.len() >= 15);
    TubeProblem {
        camera,
        poses,
        points,
        keypoints,
        matches,
    }
}

impl TubeProblem {
    /// The mapper input (one calibrated camera, id 1; images named frame_000001.png...).
    pub fn to_input(&self) -> MapperInput {
        self.to_input_with_camera(self.camera.clone(), true)
    }

    /// The mapper input with `camera` (e.g. a guess) in place of the true one, marked
    /// `calibrated` or not.
    pub fn to_input_with_camera(&self, camera: Camera, calibrated: bool) -> MapperInput {
        let mut input = MapperInput::new();
        input.add_camera(1, camera, calibrated);
        for (&id, kps) in &self.keypoints {
            input
                .add_image(
                    id,
                    &format!("frame_{id:06}.png"),
                    1,
                    kps.iter().map(|k| k.0).collect(),
                )
                .expect("camera exists");
        }
        for (&(a, b), m) in &self.matches {
            input.add_pair(a, b, m).expect("valid matches");
        }
        input
    }
}

impl TubeProblem {
    /// Writes the problem as a COLMAP database (cameras with prior focal length, images
    /// frame_000001.png..., keypoints, matches and CALIBRATED two-view geometries with E and the
    /// relative pose, trivial rigs and frames), which COLMAP's mapper reads as well.
    pub fn write_database(&self, path: &std::path::Path) -> Result<(), endosfm_colmap::Error> {
        use endosfm_colmap::{Database, Keypoints, TwoViewConfig, TwoViewGeometry};
        let mut db = Database::create(path)?;
        db.write(|w| {
            let cam = w.add_camera(&self.camera, true)?;
            for (&id, kps) in &self.keypoints {
                w.add_image_with_id(id, &format!("frame_{id:06}.png"), cam)?;
                let xy: Vec<[f32; 2]> = kps.iter().map(|k| [k.0.x as f32, k.0.y as f32]).collect();
                w.write_keypoints(id, &Keypoints::from_xy(&xy))?;
            }
            w.write_trivial_rigs_and_frames()?;
            for (&(a, b), m) in &self.matches {
                let mm: Vec<[u32; 2]> = m.iter().map(|&(x, y)| [x, y]).collect();
                w.write_matches(a, b, &mm)?;
                let rel = self.poses[&b].compose(&self.poses[&a].inverse());
                let t = rel.translation.normalize();
                let tx = nalgebra::Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
                let mut g = TwoViewGeometry::new(TwoViewConfig::Calibrated, mm);
                g.e = Some(tx * rel.rotation.to_rotation_matrix().into_inner());
                g.cam2_from_cam1 = Some(Rigid3::new(rel.rotation, t));
                w.write_two_view_geometry(a, b, &g)?;
            }
            Ok(())
        })
    }
}
