//! Synthetic bundle-adjustment problems with exact ground truth, for tests and benchmarks.
//!
//! Cameras move along a gently curving path looking forward-sideways at a slab of points (like
//! consecutive video frames); each point is seen by a run of consecutive images, so the reduced
//! camera system is banded, as in real sequential reconstructions.

use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::problem::{BaImage, BaObservation, BaProblem};

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticSpec {
    /// Number of images.
    pub num_images: usize,
    /// Number of 3D points.
    pub num_points: usize,
    /// Each point is seen by a run of `min_obs..=max_obs` consecutive images (clamped to the
    /// number of images).
    pub min_obs: usize,
    /// See `min_obs`.
    pub max_obs: usize,
    /// Gaussian pixel noise (standard deviation, pixels) on the observations.
    pub noise_px: f64,
    /// Relative size of the initial perturbation: point and camera-centre offsets of
    /// `perturbation × camera spacing` (std per axis), rotations of `perturbation × 0.02` rad,
    /// focal lengths scaled by `1 + perturbation × 0.1 × N(0,1)`, distortion offsets of
    /// `perturbation × 0.1 × max(|k|, 0.01) × N(0,1)`.
    pub perturbation: f64,
    /// Fraction of observations replaced by gross outliers (20–60 px off).
    pub outlier_fraction: f64,
    /// Camera model of every camera.
    pub model: CameraModelId,
    /// One camera shared by all images (video) rather than one per image (BAL).
    pub shared_camera: bool,
    /// Image size.
    pub width: u64,
    /// Image size.
    pub height: u64,
    /// RNG seed.
    pub seed: u64,
}

impl Default for SyntheticSpec {
    fn default() -> Self {
        Self {
            num_images: 20,
            num_points: 500,
            min_obs: 5,
            max_obs: 15,
            noise_px: 1.0,
            perturbation: 0.1,
            outlier_fraction: 0.0,
            model: CameraModelId::SimpleRadial,
            shared_camera: true,
            width: 640,
            height: 480,
            seed: 1,
        }
    }
}

/// Ground truth and the perturbed starting point (same observations in both).
#[derive(Debug, Clone)]
pub struct SyntheticProblem {
    /// Exact parameters; observations are noisy projections of these.
    pub truth: BaProblem,
    /// Perturbed parameters, to be refined.
    pub initial: BaProblem,
    /// Indices of the observations that were made outliers.
    pub outliers: Vec<usize>,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; keeps the dependency list to rand + rand_chacha.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn gauss3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(gauss(rng), gauss(rng), gauss(rng))
}

/// Plausible ground-truth intrinsics for `model` (mild distortion).
pub fn example_camera(model: CameraModelId, width: u64, height: u64) -> Camera {
    let f = 0.8 * width.max(height) as f64;
    let (cx, cy) = (width as f64 / 2.0 + 3.3, height as f64 / 2.0 - 2.1);
    let mut params: Vec<f64> = Vec::new();
    for name in model.param_names() {
        params.push(match *name {
            "f" => f,
            "fx" => f,
            "fy" => f * 1.01,
            "cx" => cx,
            "cy" => cy,
            "k" => -0.04,
            "k1" => -0.04,
            "k2" => 0.01,
            "p1" => 0.001,
            "p2" => -0.0008,
            "k3" => 0.002,
            "k4" => -0.001,
            "k5" => 0.0005,
            "k6" => 0.0002,
            _ => 0.0,
        });
    }
    if model == CameraModelId::OpenCvFisheye {
        params[4..8].copy_from_slice(&[0.02, -0.005, 0.001, -0.0002]);
    }
    Camera {
        model,
        width,
        height,
        params,
    }
}

/// Generates a problem (deterministic for a given spec).
pub fn generate(spec: &SyntheticSpec) -> SyntheticProblem {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let n_img = spec.num_images.max(1);
    let spacing = 0.25;
    let base_cam = example_camera(spec.model, spec.width, spec.height);
    let n_cams = if spec.shared_camera { 1 } else { n_img };
    let cameras: Vec<Camera> = (0..n_cams)
        .map(|_| {
            let mut c = base_cam.clone();
            if !spec.shared_camera {
                let s = 1.0 + 0.05 * gauss(&mut rng);
                for (i, n) in spec.model.param_names().iter().enumerate() {
                    if matches!(*n, "f" | "fx" | "fy") {
                        c.params[i] *= s;
                    }
                }
            }
            c
        })
        .collect();
    // Path along x with a slow sinusoidal wobble; views rotate slightly around y.
    let mut images = Vec::with_capacity(n_img);
    for i in 0..n_img {
        let t = i as f64;
        let centre = Vector3::new(t * spacing, 0.3 * (t * 0.05).sin(), 0.2 * (t * 0.03).cos());
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
            0.05 * (t * 0.07).sin(),
            0.1 * (t * 0.04).cos(),
            0.03 * (t * 0.11).sin(),
        ));
        // cam_from_world: x_cam = R (x − C)
        let pose = Rigid3::new(rot, -(rot * centre));
        images.push(BaImage {
            camera: if spec.shared_camera { 0 } else { i },
            cam_from_world: pose,
        });
    }
    let mut points = Vec::with_capacity(spec.num_points);
    let mut observations = Vec::new();
    let min_obs = spec.min_obs.clamp(1, n_img);
    let max_obs = spec.max_obs.clamp(min_obs, n_img);
    for j in 0..spec.num_points {
        let m = rng.random_range(min_obs..=max_obs);
        let start = rng.random_range(0..=n_img - m);
        let mid = &images[start + m / 2];
        let cam = &cameras[mid.camera];
        // Sample a pixel in the middle image and a depth, keep if all m images see it.
        let mut chosen = None;
        for _ in 0..50 {
            let uv = Vector2::new(
                rng.random_range(0.15..0.85) * spec.width as f64,
                rng.random_range(0.15..0.85) * spec.height as f64,
            );
            let depth = rng.random_range(3.0..8.0);
            let Some(ray) = cam.unproject(&uv) else {
                continue;
            };
            let p_cam = ray * (depth / ray.z);
            let x = mid.cam_from_world.inverse().transform_point(&p_cam);
            let ok = (start..start + m).all(|i| {
                let img = &images[i];
                let c = &cameras[img.camera];
                c.project(&img.cam_from_world.transform_point(&x))
                    .is_some_and(|p| {
                        p.x > 0.0 && p.y > 0.0 && p.x < c.width as f64 && p.y < c.height as f64
                    })
            });
            if ok {
                chosen = Some(x);
                break;
            }
        }
        let x = chosen.unwrap_or_else(|| {
            mid.cam_from_world
                .inverse()
                .transform_point(&Vector3::new(0.0, 0.0, 5.0))
        });
        for (i, img) in images.iter().enumerate().skip(start).take(m) {
            let Some(uv) = cameras[img.camera].project(&img.cam_from_world.transform_point(&x))
            else {
                continue;
            };
            let noisy = uv + Vector2::new(gauss(&mut rng), gauss(&mut rng)) * spec.noise_px;
            observations.push(BaObservation {
                image: i,
                point: j,
                uv: noisy,
            });
        }
        points.push(x);
    }
    let mut outliers = Vec::new();
    if spec.outlier_fraction > 0.0 {
        for (k, o) in observations.iter_mut().enumerate() {
            if rng.random::<f64>() < spec.outlier_fraction {
                let ang = rng.random_range(0.0..std::f64::consts::TAU);
                let len = rng.random_range(20.0..60.0);
                o.uv += Vector2::new(ang.cos(), ang.sin()) * len;
                outliers.push(k);
            }
        }
    }
    let truth = BaProblem {
        cameras,
        images,
        points,
        observations,
    };
    let mut initial = truth.clone();
    let p = spec.perturbation;
    for x in initial.points.iter_mut() {
        *x += gauss3(&mut rng) * (p * spacing);
    }
    for img in initial.images.iter_mut() {
        let c = img.cam_from_world.center() + gauss3(&mut rng) * (p * spacing);
        let r = UnitQuaternion::from_scaled_axis(gauss3(&mut rng) * (p * 0.02))
            * img.cam_from_world.rotation;
        img.cam_from_world = Rigid3::new(r, -(r * c));
    }
    for cam in initial.cameras.iter_mut() {
        let names = cam.model.param_names();
        for (i, n) in names.iter().enumerate() {
            match *n {
                "f" | "fx" | "fy" => cam.params[i] *= 1.0 + p * 0.1 * gauss(&mut rng),
                "cx" | "cy" => {}
                _ => {
                    let k = cam.params[i];
                    cam.params[i] = k + p * 0.1 * k.abs().max(0.01) * gauss(&mut rng);
                }
            }
        }
    }
    SyntheticProblem {
        truth,
        initial,
        outliers,
    }
}
