//! Localisation of images the mapper left out (frames between keyframes, or images it could not
//! register) against finished models, without changing the models' structure.
//!
//! Per image: 2D-3D correspondences through its verified pairs with registered images (its
//! keypoint ↔ the registered image's keypoint that observes a 3D point), the model with the most
//! correspondences, P3P in LO-RANSAC on bearings, then a motion-only refinement (the bundle
//! adjuster with one variable pose, constant points and intrinsics, Cauchy loss). An accepted
//! image joins that model with all its keypoints as 2D points; its inlier observations are
//! appended to their points' tracks (points are not moved, nothing is triangulated).
//!
//! Every image is localised against the mapper's registrations only (not against images
//! localised in the same run), so results do not depend on order or thread count, and each image
//! draws its RANSAC samples from its own seeded generator.
//!
//! [`refine_jointly`] then optionally refines a model's keyframes and localised frames together
//! over its points (one global bundle adjustment and the mapper's filter), so that the localised
//! frames take part in the structure too (`endosfm localise --bundle-adjust`, the fast preset).

use std::collections::{BTreeMap, BTreeSet};

use endosfm_colmap::{Image, Point2D, Reconstruction, TrackElement};
use endosfm_geometry::{Camera, Rigid3};
use nalgebra::{Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::bundle_adjustment::{
    solve, BaImage, BaObservation, BaOptions, BaProblem, BaSelection, BlockState, Gauge,
    LossFunction, SolverOptions,
};
use crate::input::MapperInput;
use endosfm_estimators::{estimate_absolute_pose, AbsolutePoseOptions};

mod extend;
mod joint;
pub use extend::{extend_tracks, Extension};
pub use joint::{refine_jointly, JointOptions, JointReport};

/// Acceptance rules and estimator settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocaliseOptions {
    /// Minimum 2D-3D correspondences, RANSAC inliers and final inliers of an accepted pose.
    pub min_inliers: usize,
    /// A correspondence is a final inlier (and joins its point's track) when its reprojection
    /// error under the refined pose is at most this (pixels).
    pub max_error_px: f64,
    /// RANSAC inlier threshold (pixels; the mapper's absolute-pose threshold).
    pub ransac_max_error_px: f64,
    /// Minimum fraction of RANSAC inliers among the correspondences (as the mapper's).
    pub min_inlier_ratio: f64,
    /// Cauchy loss scale of the motion-only refinement (pixels).
    pub loss_scale_px: f64,
    /// Seed of the RANSAC samples (mixed with each image id).
    pub seed: u64,
}

impl Default for LocaliseOptions {
    fn default() -> Self {
        Self {
            min_inliers: 30,
            max_error_px: 4.0,
            ransac_max_error_px: 12.0,
            min_inlier_ratio: 0.25,
            loss_scale_px: 1.0,
            seed: 0,
        }
    }
}

/// Why an image was not localised.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Failure {
    /// No verified pair links the image to an image registered in a model.
    NoRegisteredNeighbour,
    /// Pairs exist but give too few keypoint ↔ 3D point correspondences.
    TooFewCorrespondences {
        /// Correspondences found.
        found: usize,
        /// The least number accepted.
        min: usize,
    },
    /// RANSAC found no pose hypothesis.
    NoPose {
        /// Correspondences RANSAC ran on.
        correspondences: usize,
    },
    /// Too few RANSAC inliers.
    TooFewRansacInliers {
        /// RANSAC inliers.
        inliers: usize,
        /// The least number accepted.
        min: usize,
    },
    /// RANSAC inliers are too small a fraction of the correspondences.
    LowInlierRatio {
        /// RANSAC inliers.
        inliers: usize,
        /// Correspondences RANSAC ran on.
        correspondences: usize,
        /// The least inlier fraction accepted.
        min_ratio: f64,
    },
    /// After the refinement, too few correspondences reproject within `max_error_px`.
    TooFewRefinedInliers {
        /// Correspondences within `max_error_px` after the refinement.
        inliers: usize,
        /// The least number accepted.
        min: usize,
        /// The reprojection threshold (pixels).
        max_error_px: f64,
    },
    /// The camera of the image has no usable projection.
    NoCamera {
        /// The image's camera.
        camera_id: u32,
    },
}

impl Failure {
    /// A short key for per-reason totals (summary files).
    pub fn kind(&self) -> &'static str {
        match self {
            Failure::NoRegisteredNeighbour => "no_registered_neighbour",
            Failure::TooFewCorrespondences { .. } => "too_few_correspondences",
            Failure::NoPose { .. } => "ransac_no_pose",
            Failure::TooFewRansacInliers { .. } => "ransac_too_few_inliers",
            Failure::LowInlierRatio { .. } => "ransac_low_inlier_ratio",
            Failure::TooFewRefinedInliers { .. } => "refined_too_few_inliers",
            Failure::NoCamera { .. } => "no_camera",
        }
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::NoRegisteredNeighbour => {
                f.write_str("no verified pair with a registered image")
            }
            Failure::TooFewCorrespondences { found, min } => {
                write!(f, "{found} correspondences < {min}")
            }
            Failure::NoPose { correspondences } => {
                write!(f, "RANSAC: no pose from {correspondences} correspondences")
            }
            Failure::TooFewRansacInliers { inliers, min } => {
                write!(f, "RANSAC: {inliers} inliers < {min}")
            }
            Failure::LowInlierRatio {
                inliers,
                correspondences,
                min_ratio,
            } => write!(
                f,
                "RANSAC: {inliers} inliers of {correspondences} correspondences (ratio {:.2} < {min_ratio})",
                *inliers as f64 / (*correspondences).max(1) as f64
            ),
            Failure::TooFewRefinedInliers {
                inliers,
                min,
                max_error_px,
            } => write!(
                f,
                "refinement: {inliers} inliers within {max_error_px} px < {min}"
            ),
            Failure::NoCamera { camera_id } => {
                write!(f, "camera {camera_id} has no usable projection")
            }
        }
    }
}

/// An accepted pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Localised {
    /// Refined cam_from_world.
    pub cam_from_world: Rigid3,
    /// Inlier observations: (keypoint index, point3D id of the model), one-to-one.
    pub observations: Vec<(u32, u64)>,
    /// RANSAC inliers (before the refinement's re-selection).
    pub ransac_inliers: usize,
    /// Mean reprojection error of the final inliers (pixels).
    pub mean_error_px: f64,
}

/// What happened to one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Database image id.
    pub image_id: u32,
    /// The model chosen (most correspondences); None without any correspondence.
    pub model: Option<usize>,
    /// 2D-3D correspondences with that model.
    pub correspondences: usize,
    /// The pose or why there is none.
    pub result: Result<Localised, Failure>,
}

impl Outcome {
    /// Final inliers (0 on failure).
    pub fn num_inliers(&self) -> usize {
        self.result.as_ref().map_or(0, |l| l.observations.len())
    }
}

/// Which model registers each image (registered sets of different models are disjoint; the
/// first model wins when they are not).
pub fn registered_images(models: &[Reconstruction]) -> BTreeMap<u32, usize> {
    let mut map = BTreeMap::new();
    for (m, rec) in models.iter().enumerate() {
        for (&id, im) in rec.images() {
            if im.is_registered() {
                map.entry(id).or_insert(m);
            }
        }
    }
    map
}

/// Localises every image of `input` that no model registers. Outcomes in image id order.
pub fn localise_all(
    input: &MapperInput,
    models: &[Reconstruction],
    options: &LocaliseOptions,
) -> Vec<Outcome> {
    let registered = registered_images(models);
    let queries: Vec<u32> = input
        .images
        .keys()
        .copied()
        .filter(|id| !registered.contains_key(id))
        .collect();
    queries
        .par_iter()
        .map(|&id| localise_image(input, models, &registered, id, options))
        .collect()
}

/// Localises one image against the models (`registered` from [`registered_images`]).
pub fn localise_image(
    input: &MapperInput,
    models: &[Reconstruction],
    registered: &BTreeMap<u32, usize>,
    image_id: u32,
    options: &LocaliseOptions,
) -> Outcome {
    let mut outcome = Outcome {
        image_id,
        model: None,
        correspondences: 0,
        result: Err(Failure::NoRegisteredNeighbour),
    };
    let Some(image) = input.images.get(&image_id) else {
        return outcome;
    };
    // Per model: distinct (keypoint, point3D) correspondences.
    let mut per_model: Vec<BTreeSet<(u32, u64)>> = vec![BTreeSet::new(); models.len()];
    let mut linked = false;
    for k in 0..image.keypoints.len() as u32 {
        for &(other, q) in input.graph.correspondences(image_id, k) {
            let Some(&m) = registered.get(&other) else {
                continue;
            };
            linked = true;
            let pid = models[m]
                .image(other)
                .and_then(|im| im.points2d.get(q as usize))
                .and_then(|p| p.point3d_id);
            if let Some(pid) = pid {
                per_model[m].insert((k, pid));
            }
        }
    }
    if !linked {
        return outcome;
    }
    // Most correspondences; the lower index on ties (models are written largest first).
    let (m, corrs) = per_model
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.len().cmp(&b.1.len()).then(b.0.cmp(&a.0)))
        .expect("linked implies a model");
    outcome.model = Some(m);
    outcome.correspondences = corrs.len();
    outcome.result = estimate(input, &models[m], image_id, corrs, options);
    outcome
}

/// The camera an image is localised with: the model's (refined) copy, else the database's.
fn camera_for<'a>(
    input: &'a MapperInput,
    rec: &'a Reconstruction,
    camera_id: u32,
) -> Option<&'a Camera> {
    rec.cameras
        .get(&camera_id)
        .or_else(|| input.cameras.get(&camera_id).map(|c| &c.camera))
}

fn estimate(
    input: &MapperInput,
    rec: &Reconstruction,
    image_id: u32,
    corrs: &BTreeSet<(u32, u64)>,
    options: &LocaliseOptions,
) -> Result<Localised, Failure> {
    let min = options.min_inliers.max(4);
    if corrs.len() < min {
        return Err(Failure::TooFewCorrespondences {
            found: corrs.len(),
            min,
        });
    }
    let image = &input.images[&image_id];
    let camera = camera_for(input, rec, image.camera_id).ok_or(Failure::NoCamera {
        camera_id: image.camera_id,
    })?;
    let mut bearings = Vec::with_capacity(corrs.len());
    let mut points = Vec::with_capacity(corrs.len());
    let mut refs = Vec::with_capacity(corrs.len());
    for &(k, pid) in corrs {
        let uv = image.keypoints[k as usize].cast::<f64>();
        let (Some(b), Some(p)) = (camera.unproject(&uv), rec.point3d(pid)) else {
            continue;
        };
        bearings.push(b);
        points.push(p.xyz);
        refs.push((k, pid, uv));
    }
    if bearings.len() < min {
        return Err(Failure::TooFewCorrespondences {
            found: bearings.len(),
            min,
        });
    }
    let focal = camera.mean_focal_length().max(1e-9);
    let ransac = AbsolutePoseOptions {
        max_angular_error: options.ransac_max_error_px / focal,
        ..Default::default()
    };
    // Each image its own stream: independent of which other images are localised, and of order.
    let mut rng = ChaCha8Rng::seed_from_u64(
        options.seed ^ (image_id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    let res =
        estimate_absolute_pose(&bearings, &points, &ransac, &mut rng).ok_or(Failure::NoPose {
            correspondences: bearings.len(),
        })?;
    if res.num_inliers < min {
        return Err(Failure::TooFewRansacInliers {
            inliers: res.num_inliers,
            min,
        });
    }
    if (res.num_inliers as f64) < options.min_inlier_ratio * bearings.len() as f64 {
        return Err(Failure::LowInlierRatio {
            inliers: res.num_inliers,
            correspondences: bearings.len(),
            min_ratio: options.min_inlier_ratio,
        });
    }
    let inlier_obs: Vec<(Vector3<f64>, Vector2<f64>)> = refs
        .iter()
        .zip(&points)
        .zip(&res.inliers)
        .filter(|(_, &f)| f)
        .map(|((r, x), _)| (*x, r.2))
        .collect();
    let pose = refine_pose_only(camera, res.pose, &inlier_obs, options.loss_scale_px);

    // Final inliers under the refined pose, one-to-one (a keypoint observes one point, a point
    // is observed once per image), smallest error first.
    let mut scored: Vec<(f64, u32, u64)> = refs
        .iter()
        .zip(&points)
        .filter_map(|(&(k, pid, uv), x)| {
            let uv_hat = camera.project(&pose.transform_point(x))?;
            let e = (uv_hat - uv).norm();
            (e <= options.max_error_px).then_some((e, k, pid))
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let (mut used_k, mut used_p) = (BTreeSet::new(), BTreeSet::new());
    let mut observations = Vec::new();
    let mut sum = 0.0;
    for (e, k, pid) in scored {
        if used_k.contains(&k) || used_p.contains(&pid) {
            continue;
        }
        used_k.insert(k);
        used_p.insert(pid);
        observations.push((k, pid));
        sum += e;
    }
    if observations.len() < min {
        return Err(Failure::TooFewRefinedInliers {
            inliers: observations.len(),
            min,
            max_error_px: options.max_error_px,
        });
    }
    observations.sort();
    let mean_error_px = sum / observations.len() as f64;
    Ok(Localised {
        cam_from_world: pose,
        ransac_inliers: res.num_inliers,
        mean_error_px,
        observations,
    })
}

/// Motion-only refinement: the bundle adjuster with the pose as the only variable block
/// (points constant, intrinsics constant) on pixel reprojection errors under a Cauchy loss.
/// Returns the initial pose when the solve fails.
pub fn refine_pose_only(
    camera: &Camera,
    initial: Rigid3,
    observations: &[(Vector3<f64>, Vector2<f64>)],
    loss_scale_px: f64,
) -> Rigid3 {
    let mut problem = BaProblem {
        cameras: vec![camera.clone()],
        images: vec![BaImage {
            camera: 0,
            cam_from_world: initial,
        }],
        points: observations.iter().map(|o| o.0).collect(),
        observations: observations
            .iter()
            .enumerate()
            .map(|(i, o)| BaObservation {
                image: 0,
                point: i,
                uv: o.1,
            })
            .collect(),
    };
    let selection = BaSelection {
        images: vec![BlockState::Variable],
        points: vec![BlockState::Constant; problem.points.len()],
        constant_cameras: vec![true],
    };
    let options = BaOptions {
        refine_focal_length: false,
        refine_principal_point: false,
        refine_extra_params: false,
        refine_poses: true,
        refine_points: false,
        loss: LossFunction::Cauchy {
            scale: loss_scale_px,
        },
        // Constant points fix the gauge; the default would also hold the only pose constant.
        gauge: Gauge::Unfixed,
        solver: SolverOptions {
            max_num_iterations: 50,
            ..Default::default()
        },
    };
    match solve(&mut problem, &selection, &options) {
        Ok(_) => problem.images[0].cam_from_world,
        Err(e) => {
            tracing::debug!("motion-only refinement failed: {e}");
            initial
        }
    }
}

/// Adds the localised images to their models: all keypoints as 2D points, the pose, and each
/// inlier observation appended to its point's track (the point's mean error updated for it;
/// positions untouched). Returns the number of images added per model.
pub fn apply(
    models: &mut [Reconstruction],
    input: &MapperInput,
    outcomes: &[Outcome],
) -> Result<Vec<usize>, endosfm_colmap::Error> {
    let mut added = vec![0; models.len()];
    let mut touched: Vec<BTreeSet<u64>> = vec![BTreeSet::new(); models.len()];
    for o in outcomes {
        let (Some(m), Ok(loc)) = (o.model, &o.result) else {
            continue;
        };
        let image = &input.images[&o.image_id];
        let rec = &mut models[m];
        if !rec.cameras.contains_key(&image.camera_id) {
            rec.add_camera(
                image.camera_id,
                input.cameras[&image.camera_id].camera.clone(),
            );
        }
        match rec.image(o.image_id) {
            // A model may list the image unregistered (COLMAP keeps such entries); its 2D points
            // must then be this image's keypoints.
            Some(existing) => {
                if existing.points2d.len() != image.keypoints.len() {
                    return Err(endosfm_colmap::Error::Invalid(format!(
                        "model {m} lists image {} ('{}') with {} 2D points, the database has {} keypoints",
                        o.image_id,
                        image.name,
                        existing.points2d.len(),
                        image.keypoints.len()
                    )));
                }
            }
            None => {
                let pts = image
                    .keypoints
                    .iter()
                    .map(|k| Point2D::new(k.x as f64, k.y as f64))
                    .collect();
                rec.add_image(Image::new(
                    o.image_id,
                    image.camera_id,
                    image.name.clone(),
                    pts,
                ))?;
            }
        }
        rec.register_image(o.image_id, loc.cam_from_world)?;
        for &(k, pid) in &loc.observations {
            rec.add_observation(
                pid,
                TrackElement {
                    image_id: o.image_id,
                    point2d_idx: k,
                },
            )?;
        }
        touched[m].extend(loc.observations.iter().map(|o| o.1));
        added[m] += 1;
    }
    // The grown tracks' mean errors, as COLMAP stores them; other points keep theirs.
    for (rec, touched) in models.iter_mut().zip(&touched) {
        let errors: BTreeMap<u64, f64> = touched
            .iter()
            .filter_map(|&pid| {
                let p = rec.point3d(pid)?;
                let e: Vec<f64> = p
                    .track
                    .iter()
                    .filter_map(|el| rec.reprojection_error(pid, el))
                    .collect();
                (!e.is_empty()).then(|| (pid, e.iter().sum::<f64>() / e.len() as f64))
            })
            .collect();
        if errors.is_empty() {
            continue;
        }
        for (pid, _, _, err) in rec.points3d_mut() {
            if let Some(&e) = errors.get(&pid) {
                *err = e;
            }
        }
    }
    Ok(added)
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_colmap::Point3D;
    use endosfm_geometry::CameraModelId;
    use nalgebra::UnitQuaternion;
    use rand::Rng;

    /// A random scene: points in front of three cameras; images 1 and 2 registered in a model
    /// (every point observed by both), image 3 the query, matched to image 1.
    struct Scene {
        input: MapperInput,
        model: Reconstruction,
        truth: Rigid3,
        /// Query keypoint index -> ground-truth point3D id (None for outlier matches).
        truth_points: BTreeMap<u32, u64>,
    }

    fn camera() -> Camera {
        Camera::new(
            CameraModelId::Pinhole,
            640,
            480,
            vec![400.0, 410.0, 320.0, 240.0],
        )
        .unwrap()
    }

    fn pose(rx: f64, ry: f64, rz: f64, t: [f64; 3]) -> Rigid3 {
        Rigid3::new(
            UnitQuaternion::from_euler_angles(rx, ry, rz),
            Vector3::new(t[0], t[1], t[2]),
        )
    }

    /// `n` points, `noise_px` Gaussian-like keypoint noise, `outliers` wrong matches of the
    /// query to image 1.
    fn scene(n: usize, noise_px: f64, outliers: usize, seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cam = camera();
        let poses = [
            pose(0.0, 0.0, 0.0, [0.0, 0.0, 0.0]),
            pose(0.02, -0.05, 0.01, [-0.3, 0.02, 0.05]),
            pose(-0.03, 0.08, -0.02, [0.25, -0.1, -0.2]),
        ];
        let noisy = |uv: Vector2<f64>, rng: &mut ChaCha8Rng| {
            let g = |rng: &mut ChaCha8Rng| (0..4).map(|_| rng.random::<f64>() - 0.5).sum::<f64>();
            uv + Vector2::new(g(rng), g(rng)) * noise_px
        };
        let mut xyz = Vec::new();
        let mut kps: [Vec<Vector2<f64>>; 3] = Default::default();
        while xyz.len() < n {
            let p = Vector3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(3.0..8.0),
            );
            let uvs: Vec<Option<Vector2<f64>>> = poses
                .iter()
                .map(|c| {
                    cam.project(&c.transform_point(&p))
                        .filter(|uv| uv.x > 0.0 && uv.y > 0.0 && uv.x < 640.0 && uv.y < 480.0)
                })
                .collect();
            if uvs.iter().all(Option::is_some) {
                xyz.push(p);
                for (k, uv) in kps.iter_mut().zip(&uvs) {
                    let uv = noisy(uv.unwrap(), &mut rng);
                    k.push(uv);
                }
            }
        }
        // Clutter keypoints in the query, matched to random keypoints of image 1.
        let mut matches: Vec<(u32, u32)> = (0..n as u32).map(|i| (i, i)).collect();
        for j in 0..outliers {
            let k = kps[2].len() as u32;
            kps[2].push(Vector2::new(
                rng.random_range(0.0..640.0),
                rng.random_range(0.0..480.0),
            ));
            matches.push((((j * 7919) % n) as u32, k));
        }
        let mut input = MapperInput::new();
        input.add_camera(1, cam.clone(), true);
        let mut model = Reconstruction::new();
        model.add_camera(1, cam.clone());
        for (i, k) in kps.iter().enumerate() {
            let id = i as u32 + 1;
            input
                .add_image(id, &format!("frame_{id:06}.png"), 1, k.clone())
                .unwrap();
            if id <= 2 {
                let pts = k.iter().map(|uv| Point2D::new(uv.x, uv.y)).collect();
                model
                    .add_image(Image::new(id, 1, format!("frame_{id:06}.png"), pts))
                    .unwrap();
                model.register_image(id, poses[i]).unwrap();
            }
        }
        for (i, p) in xyz.iter().enumerate() {
            let track = (1..=2)
                .map(|image_id| TrackElement {
                    image_id,
                    point2d_idx: i as u32,
                })
                .collect();
            model
                .insert_point3d(
                    i as u64 + 1,
                    Point3D {
                        xyz: *p,
                        color: [0; 3],
                        error: 0.5,
                        track,
                    },
                )
                .unwrap();
        }
        input
            .add_pair(1, 2, &(0..n as u32).map(|i| (i, i)).collect::<Vec<_>>())
            .unwrap();
        input.add_pair(1, 3, &matches).unwrap();
        let truth_points = (0..n as u32).map(|i| (i, i as u64 + 1)).collect();
        Scene {
            input,
            model,
            truth: poses[2],
            truth_points,
        }
    }

    fn pose_error(a: &Rigid3, b: &Rigid3) -> (f64, f64) {
        let rot = (a.rotation.inverse() * b.rotation).angle().to_degrees();
        (rot, (a.center() - b.center()).norm())
    }

    fn run(s: &Scene, options: &LocaliseOptions) -> Outcome {
        let out = localise_all(&s.input, std::slice::from_ref(&s.model), options);
        assert_eq!(out.len(), 1, "only the query is unregistered");
        assert_eq!(out[0].image_id, 3);
        out.into_iter().next().unwrap()
    }

    #[test]
    fn exact_correspondences_give_the_exact_pose() {
        let s = scene(200, 0.0, 0, 1);
        let o = run(&s, &LocaliseOptions::default());
        let loc = o.result.as_ref().expect("localised");
        let (rot, pos) = pose_error(&loc.cam_from_world, &s.truth);
        assert!(
            rot < 1e-6 && pos < 1e-7,
            "rotation {rot} deg, position {pos}"
        );
        assert_eq!(o.model, Some(0));
        assert_eq!(o.correspondences, 200);
        assert_eq!(loc.observations.len(), 200);
        // Keypoints are stored as f32 (COLMAP databases): 1e-4 px rounding at 640 px.
        assert!(loc.mean_error_px < 1e-3, "{}", loc.mean_error_px);
    }

    #[test]
    fn noisy_correspondences_with_outliers_give_an_accurate_pose_and_reject_the_outliers() {
        let s = scene(300, 0.5, 150, 2);
        let o = run(&s, &LocaliseOptions::default());
        let loc = o.result.as_ref().expect("localised");
        let (rot, pos) = pose_error(&loc.cam_from_world, &s.truth);
        // 0.5 px noise at f = 400 over 300 points: about 0.01° and a few mm at 3-8 m.
        assert!(
            rot < 0.05 && pos < 0.01,
            "rotation {rot} deg, position {pos}"
        );
        assert_eq!(o.correspondences, 450);
        // Every accepted observation is a true one; nearly all true ones are accepted.
        for &(k, pid) in &loc.observations {
            assert_eq!(s.truth_points.get(&k), Some(&pid), "keypoint {k}");
        }
        assert!(loc.observations.len() >= 295, "{}", loc.observations.len());
        assert!(loc.mean_error_px < 1.0, "{}", loc.mean_error_px);
        // The motion-only refinement improves on the RANSAC pose's reprojection error.
        let refined = refine_pose_only(
            &camera(),
            pose(0.01, 0.0, 0.0, [0.0; 3]).compose(&s.truth),
            &loc.observations
                .iter()
                .map(|&(k, pid)| {
                    (
                        s.model.point3d(pid).unwrap().xyz,
                        s.input.images[&3].keypoints[k as usize].cast::<f64>(),
                    )
                })
                .collect::<Vec<_>>(),
            1.0,
        );
        let (rot2, _) = pose_error(&refined, &s.truth);
        assert!(rot2 < 0.05, "refinement from 0.57° off ends {rot2}° off");
    }

    #[test]
    fn same_seed_same_result_other_seed_same_pose() {
        let s = scene(150, 1.0, 100, 3);
        let a = run(&s, &LocaliseOptions::default());
        let b = run(&s, &LocaliseOptions::default());
        assert_eq!(a, b);
        let c = run(
            &s,
            &LocaliseOptions {
                seed: 99,
                ..Default::default()
            },
        );
        let (rot, _) = pose_error(
            &a.result.unwrap().cam_from_world,
            &c.result.unwrap().cam_from_world,
        );
        assert!(rot < 0.01, "{rot}");
    }

    #[test]
    fn too_few_correspondences_and_no_pair_are_reported() {
        let s = scene(12, 0.0, 0, 4);
        let o = run(&s, &LocaliseOptions::default());
        assert_eq!(
            o.result,
            Err(Failure::TooFewCorrespondences { found: 12, min: 30 })
        );
        assert_eq!(o.result.unwrap_err().to_string(), "12 correspondences < 30");

        // Outliers only: RANSAC finds no consensus of 30.
        let mut s = scene(40, 0.0, 0, 5);
        let bad: Vec<(u32, u32)> = (0..40u32).map(|i| (i, (i * 17 + 5) % 40)).collect();
        let mut input = MapperInput::new();
        input.add_camera(1, camera(), true);
        for (&id, im) in &s.input.images {
            input
                .add_image_f32(id, &im.name, 1, im.keypoints.clone())
                .unwrap();
        }
        input.add_pair(1, 3, &bad).unwrap();
        s.input = input;
        let o = run(&s, &LocaliseOptions::default());
        assert!(
            matches!(
                o.result,
                Err(Failure::TooFewRansacInliers { .. }) | Err(Failure::LowInlierRatio { .. })
            ),
            "{:?}",
            o.result
        );
        assert!(o.result.unwrap_err().to_string().starts_with("RANSAC: "));

        // A query with no verified pair at all.
        let mut input = MapperInput::new();
        input.add_camera(1, camera(), true);
        for (&id, im) in &s.input.images {
            input
                .add_image_f32(id, &im.name, 1, im.keypoints.clone())
                .unwrap();
        }
        s.input = input;
        let o = run(&s, &LocaliseOptions::default());
        assert_eq!(o.result, Err(Failure::NoRegisteredNeighbour));
        assert_eq!(o.model, None);
        assert_eq!(
            o.result.unwrap_err().to_string(),
            "no verified pair with a registered image"
        );
    }

    #[test]
    fn apply_appends_observations_and_leaves_points_in_place() {
        let s = scene(100, 0.3, 20, 6);
        let o = run(&s, &LocaliseOptions::default());
        let mut models = vec![s.model.clone()];
        let added = apply(&mut models, &s.input, std::slice::from_ref(&o)).unwrap();
        assert_eq!(added, vec![1]);
        let rec = &models[0];
        rec.validate().unwrap();
        let im = rec.image(3).unwrap();
        assert!(im.is_registered());
        assert_eq!(im.points2d.len(), s.input.images[&3].keypoints.len());
        assert_eq!(im.num_points3d(), o.num_inliers());
        for (&pid, p) in rec.points3d() {
            let before = s.model.point3d(pid).unwrap();
            assert_eq!(p.xyz, before.xyz, "points do not move");
            let grew = p.track.iter().any(|e| e.image_id == 3);
            assert_eq!(p.track.len(), before.track.len() + grew as usize);
            if !grew {
                assert_eq!(p.error, before.error);
            }
        }
    }
}
