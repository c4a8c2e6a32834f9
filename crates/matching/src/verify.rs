//! Two-view geometric verification, COLMAP-style, on rays.
//!
//! Matched keypoints are unprojected with their camera models to unit rays, so the same code
//! serves pinhole and fisheye lenses. The pixel threshold becomes an angle: `max_error_px / f`
//! with `f` the mean focal length of the two cameras (one pixel at the image centre). E (five-point),
//! F (seven-point, on rays: an unknown-focal camera) and H (four-point, on rays: pure rotation or a
//! plane) are estimated with LO-RANSAC, then the model is chosen with COLMAP's rules:
//! * E inliers / F inliers > `min_e_f_inlier_ratio` with enough E inliers: CALIBRATED, or
//!   PLANAR_OR_PANORAMIC when H explains more than `max_h_inlier_ratio` of them;
//! * otherwise enough F inliers: UNCALIBRATED (or PLANAR_OR_PANORAMIC by the same H test);
//! * otherwise enough H inliers: PLANAR_OR_PANORAMIC; else DEGENERATE.
//!
//! PLANAR_OR_PANORAMIC is split as COLMAP splits it (its homography decomposition): with H on
//! rays scaled to a unit middle singular value, the pair is PANORAMIC when every entry of
//! `HᵀH − I` is below `panoramic_max_deviation` (1e-3, H is then a rotation: `R` from H, zero
//! translation), otherwise PLANAR. The inliers are COLMAP's too: those of E (or of F when it
//! has more), replaced by H's when H has strictly more. Unlike COLMAP, a PLANAR pair's pose comes
//! from E (or F) rather than from decomposing H: the tube is not a plane, and H only wins the
//! selection because short baselines make it fit within the threshold. The relative pose (cam2_from_cam1) is refined by Levenberg-Marquardt on the
//! inliers of the chosen epipolar model and the inliers are re-collected with the refined model.
//! F and H are stored in pixel coordinates (`K2⁻ᵀ F K1⁻¹`, `K2 H K1⁻¹`) as COLMAP does; for
//! distorted models they are the undistorted-pinhole equivalents.

use endosfm_colmap::{DbCamera, Keypoints, Matches, TwoViewConfig, TwoViewGeometry};
use endosfm_estimators::{
    project_to_essential_matrix, refine_relative_pose, relative_pose_from_essential, BearingPair,
    EssentialEstimator, Estimator, FundamentalEstimator, HomographyEstimator, LoRansac, Ranking,
    RansacOptions, RansacReport, RelativePose, Sampler,
};
use endosfm_geometry::{Camera, Rigid3};
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

use crate::error::MatchError;

/// Verification settings; defaults are the paper's (confidence 0.9999, 3 px) and COLMAP's.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VerifyOptions {
    /// Inlier threshold in pixels (at the image centre; converted to an angle).
    pub max_error_px: f64,
    /// RANSAC confidence.
    pub confidence: f64,
    /// RANSAC iteration bounds.
    pub min_iterations: usize,
    /// RANSAC iteration bounds.
    pub max_iterations: usize,
    /// Fewest inliers for a model to count.
    pub min_num_inliers: usize,
    /// E is preferred over F when it explains this fraction of F's inliers.
    pub min_e_f_inlier_ratio: f64,
    /// A pair is PLANAR_OR_PANORAMIC when H explains more than this fraction of the E/F inliers.
    pub max_h_inlier_ratio: f64,
    /// H counts as a rotation (PANORAMIC) when `HᵀH − I` (H on rays, unit middle singular value)
    /// has no entry above this (COLMAP's test in its homography decomposition).
    pub panoramic_max_deviation: f64,
    /// Refine the relative pose on the inliers (Levenberg-Marquardt).
    pub refine: bool,
    /// Independent RANSAC chains per model, run in parallel and sharing the confidence (see
    /// `LoRansac::run_chains`). 2 lets one pair use two threads (lower latency for a single
    /// pair, about 15% more CPU); 1, the default, suits `endosfm match`, which already verifies
    /// pairs in parallel. Results depend on this number, never on the thread count.
    pub ransac_chains: usize,
    /// Progressive sampling (PROSAC, `Sampler::Progressive`) when the matches come with a
    /// quality: minimal samples are drawn first from the best matches, and a pair whose best
    /// matches are mostly inliers stops long before uniform sampling's bound on all of them.
    /// Without a quality the samples are uniform.
    pub progressive_sampling: bool,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            max_error_px: 3.0,
            confidence: 0.9999,
            min_iterations: 20,
            max_iterations: 10_000,
            min_num_inliers: 15,
            min_e_f_inlier_ratio: 0.95,
            max_h_inlier_ratio: 0.8,
            panoramic_max_deviation: 1e-3,
            refine: true,
            ransac_chains: 1,
            progressive_sampling: false,
        }
    }
}

/// The verified geometry plus the per-model inlier counts (for metrics and logs).
#[derive(Debug, Clone, PartialEq)]
pub struct Verification {
    /// What goes into `two_view_geometries`.
    pub geometry: TwoViewGeometry,
    /// E inliers (0 when E was not estimated).
    pub num_e_inliers: usize,
    /// F inliers.
    pub num_f_inliers: usize,
    /// H inliers.
    pub num_h_inliers: usize,
    /// The epipolar model on rays (`x2ᵀ M x1 = 0`) behind the inliers, for guided matching.
    pub epipolar_on_rays: Option<Matrix3<f64>>,
}

/// Unprojects keypoint `i` of `kp` with `camera` (None if outside the model's domain).
pub fn keypoint_ray(camera: &Camera, kp: &Keypoints, i: usize) -> Option<Vector3<f64>> {
    let [x, y] = kp.xy(i);
    let r = camera.unproject(&Vector2::new(x as f64, y as f64))?;
    let n = r.norm();
    (n > 0.0 && r.iter().all(|v| v.is_finite())).then(|| r / n)
}

/// Checks that every match indexes existing keypoints.
pub fn check_matches(
    matches: &[[u32; 2]],
    n1: usize,
    n2: usize,
    what: &str,
) -> Result<(), MatchError> {
    if let Some((k, m)) = matches
        .iter()
        .enumerate()
        .find(|(_, m)| m[0] as usize >= n1 || m[1] as usize >= n2)
    {
        return Err(MatchError::Invalid(format!(
            "{what}: match {k} = ({}, {}) is out of range ({n1} and {n2} keypoints)",
            m[0], m[1]
        )));
    }
    Ok(())
}

fn pinhole_k(c: &Camera) -> Matrix3<f64> {
    let (fx, fy) = c.focal_lengths();
    let (cx, cy) = c.principal_point();
    Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
}

fn count(mask: &[bool]) -> usize {
    mask.iter().filter(|&&b| b).count()
}

/// The rotation of a homography on rays when it is one (COLMAP's test in its homography
/// decomposition): scaled to a unit middle singular value and a positive determinant, `HᵀH − I`
/// has no entry above `max_deviation`.
pub fn homography_rotation(h: &Matrix3<f64>, max_deviation: f64) -> Option<UnitQuaternion<f64>> {
    let mut sv: Vec<f64> = h.singular_values().iter().copied().collect();
    sv.sort_by(f64::total_cmp);
    if !(sv[1] > 0.0 && sv[1].is_finite()) {
        return None;
    }
    let mut hn = h / sv[1];
    if hn.determinant() < 0.0 {
        hn = -hn;
    }
    let s = hn.transpose() * hn - Matrix3::identity();
    (s.amax() < max_deviation).then(|| UnitQuaternion::from_matrix(&hn))
}

/// Verifies one pair. `matches` are (index in image 1, index in image 2); `quality`, when given,
/// one value per match, higher for a match more likely right (e.g. `match_quality`), for
/// [`VerifyOptions::progressive_sampling`]; `seed` makes the RANSAC runs reproducible (callers
/// derive it from the global seed and the pair). The inlier matches keep the order of `matches`.
#[allow(clippy::too_many_arguments)]
pub fn verify_pair(
    cam1: &DbCamera,
    kp1: &Keypoints,
    cam2: &DbCamera,
    kp2: &Keypoints,
    matches: &[[u32; 2]],
    quality: Option<&[f32]>,
    options: &VerifyOptions,
    seed: u64,
) -> Result<Verification, MatchError> {
    check_matches(matches, kp1.len(), kp2.len(), "verification")?;
    if let Some(q) = quality.filter(|q| q.len() != matches.len()) {
        return Err(MatchError::Invalid(format!(
            "verification: {} quality values for {} matches",
            q.len(),
            matches.len()
        )));
    }
    let (mut data, mut index) = match_rays(cam1, kp1, cam2, kp2, matches);
    let ranked = options.progressive_sampling && quality.is_some();
    if let Some(q) = quality.filter(|_| ranked) {
        rank_by_quality(&mut data, &mut index, q);
    }
    let mut geometry = TwoViewGeometry::new(TwoViewConfig::Degenerate, Vec::new());
    geometry.camera1 = Some(cam1.clone());
    geometry.camera2 = Some(cam2.clone());
    let mut out = Verification {
        geometry,
        num_e_inliers: 0,
        num_f_inliers: 0,
        num_h_inliers: 0,
        epipolar_on_rays: None,
    };
    let min_inl = options.min_num_inliers.max(7);
    if data.len() < min_inl {
        return Ok(out);
    }
    let f = 0.5 * (cam1.camera.mean_focal_length() + cam2.camera.mean_focal_length());
    if !(f > 0.0 && f.is_finite()) {
        return Err(MatchError::Invalid(format!(
            "cameras {} and {} have no positive focal length",
            cam1.camera_id, cam2.camera_id
        )));
    }
    let calibrated = cam1.has_prior_focal_length && cam2.has_prior_focal_length;
    let models = estimate_models(&data, options, f, seed, calibrated, ranked);
    let (ne, nf, nh) = (
        num_inliers(&models.e),
        num_inliers(&models.f),
        num_inliers(&models.h),
    );
    out.num_e_inliers = ne;
    out.num_f_inliers = nf;
    out.num_h_inliers = nh;
    let Some((config, choice)) = select_model([ne, nf, nh], min_inl, options) else {
        return Ok(out);
    };

    let t2 = (options.max_error_px / f).powi(2);
    let epipolar = epipolar_model(choice, &models, &data, t2);
    let mut chosen = pose_and_inliers(config, choice, &models, epipolar.as_ref(), &data, options)?;
    if options.refine {
        refine_pose(
            &mut chosen,
            epipolar.as_ref(),
            &data,
            options.max_error_px / f,
            t2,
        );
    }
    out.epipolar_on_rays = fill_geometry(
        &mut out.geometry,
        &chosen,
        choice,
        &models,
        &PixelFrames::new(&cam1.camera, &cam2.camera),
        calibrated,
    );
    let mut inliers: Vec<usize> = chosen
        .inlier_mask
        .iter()
        .zip(&index)
        .filter(|(b, _)| **b)
        .map(|(_, &k)| k)
        .collect();
    if ranked {
        inliers.sort_unstable();
    }
    out.geometry.inlier_matches = inliers.into_iter().map(|k| matches[k]).collect::<Matches>();
    Ok(out)
}

/// Orders the ray pairs and their match indices by decreasing `quality` (of the matches; ties
/// and non-finite values in match order, the latter last), as progressive sampling takes them.
fn rank_by_quality(data: &mut Vec<BearingPair>, index: &mut Vec<usize>, quality: &[f32]) {
    let key = |k: usize| {
        let q = quality[k];
        if q.is_finite() {
            q
        } else {
            f32::NEG_INFINITY
        }
    };
    let mut order: Vec<usize> = (0..index.len()).collect();
    order.sort_by(|&a, &b| key(index[b]).total_cmp(&key(index[a])).then(a.cmp(&b)));
    *data = order.iter().map(|&i| data[i]).collect();
    *index = order.iter().map(|&i| index[i]).collect();
}

/// The matches both of whose keypoints unproject, as ray pairs, with their indices in `matches`.
fn match_rays(
    cam1: &DbCamera,
    kp1: &Keypoints,
    cam2: &DbCamera,
    kp2: &Keypoints,
    matches: &[[u32; 2]],
) -> (Vec<BearingPair>, Vec<usize>) {
    let mut data = Vec::with_capacity(matches.len());
    let mut index = Vec::with_capacity(matches.len());
    for (k, m) in matches.iter().enumerate() {
        let (Some(a), Some(b)) = (
            keypoint_ray(&cam1.camera, kp1, m[0] as usize),
            keypoint_ray(&cam2.camera, kp2, m[1] as usize),
        ) else {
            continue;
        };
        data.push(BearingPair { x1: a, x2: b });
        index.push(k);
    }
    (data, index)
}

/// The three RANSAC estimates on rays (each None when it found nothing).
struct Models {
    /// The essential matrix, estimated only for a calibrated pair.
    e: Option<RansacReport<Matrix3<f64>>>,
    /// The fundamental matrix on rays.
    f: Option<RansacReport<Matrix3<f64>>>,
    /// The homography on rays.
    h: Option<RansacReport<Matrix3<f64>>>,
}

/// A report's inlier count, 0 without one.
fn num_inliers(report: &Option<RansacReport<Matrix3<f64>>>) -> usize {
    report.as_ref().map_or(0, |r| r.num_inliers)
}

/// E (calibrated pairs only), then F and H in parallel, each by LO-RANSAC with its own seed salt;
/// `f` converts the pixel threshold into an angle; `ranked`: `data` are ordered best first, for
/// progressive sampling.
fn estimate_models(
    data: &[BearingPair],
    options: &VerifyOptions,
    f: f64,
    seed: u64,
    calibrated: bool,
    ranked: bool,
) -> Models {
    let ropts = |salt: u64| RansacOptions {
        max_error: options.max_error_px / f,
        confidence: options.confidence,
        min_iterations: options.min_iterations,
        max_iterations: options.max_iterations,
        local_iterations: 4,
        sprt: true,
        seed: seed ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        ranking: Ranking::Msac,
        sampler: Sampler::Uniform,
    };
    // The epipolar models sample progressively. H stays uniform: in a tube it is a local model
    // (the largest near-planar patch), which need not hold the best-ranked matches; sampled
    // progressively it lost 9 % of its inliers and half the PLANAR pairs of `long`.
    let epipolar = |salt: u64| RansacOptions {
        sampler: if ranked {
            Sampler::Progressive
        } else {
            Sampler::Uniform
        },
        ..ropts(salt)
    };
    let e_rep = if calibrated {
        LoRansac::new(EssentialEstimator, epipolar(1))
            .run_chains(data, options.ransac_chains)
            .ok()
    } else {
        None
    };
    // F and H only decide the model selection: F must beat E's inliers by 1/min_e_f_inlier_ratio
    // and H must reach max_h_inlier_ratio of them. Iterations beyond what finds such a model with
    // the requested confidence cannot change the decision, so they are capped accordingly.
    let n = data.len() as f64;
    let ne0 = e_rep.as_ref().map_or(0, |r| r.num_inliers) as f64;
    let cap = |ratio: f64, m: usize, mut o: RansacOptions| {
        if ne0 > 0.0 {
            let w = (ne0 * ratio / n).min(1.0);
            let it = endosfm_estimators::required_iterations(w, m, options.confidence);
            o.max_iterations = it.clamp(o.min_iterations.max(1), options.max_iterations);
        }
        o
    };
    let f_opts = cap(1.0 / options.min_e_f_inlier_ratio.max(1e-6), 7, epipolar(2));
    let h_opts = cap(options.max_h_inlier_ratio, 4, ropts(3));
    let (f_rep, h_rep) = rayon::join(
        || {
            LoRansac::new(FundamentalEstimator, f_opts)
                .run_chains(data, options.ransac_chains)
                .ok()
        },
        || {
            LoRansac::new(HomographyEstimator, h_opts)
                .run_chains(data, options.ransac_chains)
                .ok()
        },
    );
    Models {
        e: e_rep,
        f: f_rep,
        h: h_rep,
    }
}

/// The model the pair's inliers and pose come from.
#[derive(Debug, Clone, Copy)]
enum Choice {
    E,
    F,
    H,
}

/// COLMAP's model selection on the inlier counts `[E, F, H]`; None: degenerate.
fn select_model(
    [ne, nf, nh]: [usize; 3],
    min_inl: usize,
    options: &VerifyOptions,
) -> Option<(TwoViewConfig, Choice)> {
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    let selected = if ne >= min_inl && ratio(ne, nf) > options.min_e_f_inlier_ratio {
        if ratio(nh, ne) > options.max_h_inlier_ratio {
            (TwoViewConfig::PlanarOrPanoramic, Choice::E)
        } else {
            (TwoViewConfig::Calibrated, Choice::E)
        }
    } else if nf >= min_inl {
        if ratio(nh, nf) > options.max_h_inlier_ratio {
            (TwoViewConfig::PlanarOrPanoramic, Choice::F)
        } else {
            (TwoViewConfig::Uncalibrated, Choice::F)
        }
    } else if nh >= min_inl {
        (TwoViewConfig::PlanarOrPanoramic, Choice::H)
    } else {
        return None;
    };
    Some(selected)
}

/// The data under `mask`.
fn select(data: &[BearingPair], mask: &[bool]) -> Vec<BearingPair> {
    data.iter()
        .zip(mask)
        .filter(|(_, &b)| b)
        .map(|(d, _)| *d)
        .collect()
}

/// The epipolar model used for the pose (E, or the closest essential matrix to F on rays) with
/// its inliers (squared angular threshold `t2`).
fn epipolar_model(
    choice: Choice,
    models: &Models,
    data: &[BearingPair],
    t2: f64,
) -> Option<(Matrix3<f64>, Vec<bool>)> {
    match choice {
        Choice::E => models.e.as_ref().map(|r| (r.model, r.inliers.clone())),
        Choice::F | Choice::H => models.f.as_ref().and_then(|r| {
            let e = project_to_essential_matrix(&r.model)?;
            Some((e, essential_inliers(&e, data, t2)))
        }),
    }
}

/// The pairs within the squared angular threshold `t2` of `e`, by the estimator's batched
/// residuals (the same values as `angular_epipolar_error_sq`, four pairs at a time).
fn essential_inliers(e: &Matrix3<f64>, data: &[BearingPair], t2: f64) -> Vec<bool> {
    let mut errors = vec![0.0; data.len()];
    EssentialEstimator.residuals(e, data, &mut errors);
    errors.iter().map(|&r| r <= t2).collect()
}

/// The outcome of the selection: the final configuration, the inliers and the relative pose.
struct Chosen {
    config: TwoViewConfig,
    inlier_mask: Vec<bool>,
    pose: Option<RelativePose>,
}

/// The inliers and the pose of the selected model; PLANAR_OR_PANORAMIC is split here.
fn pose_and_inliers(
    config: TwoViewConfig,
    choice: Choice,
    models: &Models,
    epipolar: Option<&(Matrix3<f64>, Vec<bool>)>,
    data: &[BearingPair],
    options: &VerifyOptions,
) -> Result<Chosen, MatchError> {
    if config == TwoViewConfig::PlanarOrPanoramic {
        return Ok(planar_or_panoramic(choice, models, epipolar, data, options));
    }
    let (e, mask) = epipolar
        .cloned()
        .ok_or_else(|| MatchError::Invalid("internal: no epipolar model".into()))?;
    let inlier_mask = match choice {
        Choice::F => models
            .f
            .as_ref()
            .map(|r| r.inliers.clone())
            .unwrap_or(mask.clone()),
        _ => mask.clone(),
    };
    let inl = select(data, &mask);
    let pose = relative_pose_from_essential(&e, &inl).map(|(p, _)| p);
    Ok(Chosen {
        config,
        inlier_mask,
        pose,
    })
}

/// A PLANAR_OR_PANORAMIC pair: PANORAMIC (pose from H, zero translation) when H is a rotation,
/// else PLANAR (pose from the epipolar model). COLMAP's inliers: the epipolar model's with the
/// most (E, or F when it has more), H's when it has strictly more than that.
fn planar_or_panoramic(
    choice: Choice,
    models: &Models,
    epipolar: Option<&(Matrix3<f64>, Vec<bool>)>,
    data: &[BearingPair],
    options: &VerifyOptions,
) -> Chosen {
    let h = models
        .h
        .as_ref()
        .expect("nh >= min_inl implies an H report");
    let nh = h.num_inliers;
    let epi = match choice {
        Choice::E if num_inliers(&models.f) > num_inliers(&models.e) => {
            models.f.as_ref().map(|r| &r.inliers)
        }
        Choice::E => models.e.as_ref().map(|r| &r.inliers),
        Choice::F => models.f.as_ref().map(|r| &r.inliers),
        Choice::H => None,
    };
    let inlier_mask = match epi {
        Some(m) if count(m) >= nh => m.clone(),
        _ => h.inliers.clone(),
    };
    if let Some(rotation) = homography_rotation(&h.model, options.panoramic_max_deviation) {
        return Chosen {
            config: TwoViewConfig::Panoramic,
            inlier_mask,
            pose: Some(RelativePose {
                rotation,
                translation: Vector3::zeros(),
            }),
        };
    }
    let pose = epipolar.and_then(|(e, mask)| {
        let inl = select(data, mask);
        relative_pose_from_essential(e, &inl).map(|(p, _)| p)
    });
    Chosen {
        config: TwoViewConfig::Planar,
        inlier_mask,
        pose,
    }
}

/// Refines a pose with a baseline on the epipolar inliers (Levenberg-Marquardt, Cauchy scale a
/// third of the angular threshold `max_error`), then re-collects those inliers with the refined
/// essential matrix; the refinement is kept when it loses none.
fn refine_pose(
    chosen: &mut Chosen,
    epipolar: Option<&(Matrix3<f64>, Vec<bool>)>,
    data: &[BearingPair],
    max_error: f64,
    t2: f64,
) {
    let (Some(p), Some((_, mask))) = (chosen.pose, epipolar) else {
        return;
    };
    if p.translation.norm() <= 0.5 {
        return;
    }
    let inl = select(data, mask);
    let (refined, _) = refine_relative_pose(&p, &inl, 10, Some(max_error / 3.0));
    let new_mask = essential_inliers(&refined.essential(), data, t2);
    if count(&new_mask) >= count(mask) {
        chosen.pose = Some(refined);
        if matches!(chosen.config, TwoViewConfig::Calibrated) {
            chosen.inlier_mask = new_mask;
        }
    }
}

/// Maps from rays to pixels for F and H (the undistorted-pinhole equivalents of the two cameras).
struct PixelFrames {
    k2: Matrix3<f64>,
    k1_inv: Option<Matrix3<f64>>,
    k2_inv: Option<Matrix3<f64>>,
}

impl PixelFrames {
    fn new(cam1: &Camera, cam2: &Camera) -> Self {
        let k2 = pinhole_k(cam2);
        Self {
            k2,
            k1_inv: pinhole_k(cam1).try_inverse(),
            k2_inv: k2.try_inverse(),
        }
    }

    /// `K2⁻ᵀ F K1⁻¹`, unit Frobenius norm.
    fn fundamental(&self, fb: &Matrix3<f64>) -> Option<Matrix3<f64>> {
        let fp = self.k2_inv?.transpose() * fb * self.k1_inv?;
        let n = fp.norm();
        (n > 0.0 && n.is_finite()).then(|| fp / n)
    }

    /// `K2 H K1⁻¹`, unit (2, 2) entry.
    fn homography(&self, hb: &Matrix3<f64>) -> Option<Matrix3<f64>> {
        let hp = self.k2 * hb * self.k1_inv?;
        (hp[(2, 2)].abs() > 1e-300).then(|| hp / hp[(2, 2)])
    }
}

/// E, F, H, the relative pose and the configuration of `chosen` into `geometry` as COLMAP stores
/// them; returns the epipolar model on rays for guided matching.
fn fill_geometry(
    geometry: &mut TwoViewGeometry,
    chosen: &Chosen,
    choice: Choice,
    models: &Models,
    pixel: &PixelFrames,
    calibrated: bool,
) -> Option<Matrix3<f64>> {
    let config = chosen.config;
    let epipolar_on_rays = match (&chosen.pose, config) {
        (Some(p), TwoViewConfig::Calibrated | TwoViewConfig::Planar)
            if p.translation.norm() > 0.5 =>
        {
            Some(p.essential())
        }
        (_, TwoViewConfig::Uncalibrated) => models.f.as_ref().map(|r| r.model),
        _ => None,
    };
    if let Some(p) = &chosen.pose {
        if p.translation.norm() > 0.5 {
            let e = p.essential();
            geometry.e = Some(e / e.norm());
        }
        geometry.cam2_from_cam1 = Some(Rigid3::new(p.rotation, p.translation));
    }
    geometry.f = match (&geometry.e, choice, &models.f) {
        (_, Choice::F, Some(r)) | (None, Choice::H, Some(r)) => pixel.fundamental(&r.model),
        (Some(e), _, _) => pixel.fundamental(e),
        _ => None,
    };
    // A PLANAR or PANORAMIC pair has an H report (it was selected on it).
    geometry.h = models.h.as_ref().and_then(|r| pixel.homography(&r.model));
    // COLMAP stores no E for uncalibrated pairs.
    if !calibrated && config == TwoViewConfig::Uncalibrated {
        geometry.e = None;
    }
    geometry.config = config;
    epipolar_on_rays
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_geometry::CameraModelId;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) enum Kind {
        General,
        Rotation,
        Plane,
    }

    pub(crate) fn fisheye() -> DbCamera {
        DbCamera {
            camera_id: 1,
            camera: Camera::new(
                CameraModelId::OpenCvFisheye,
                640,
                480,
                vec![260.0, 262.0, 320.5, 240.5, 0.05, -0.01, 0.002, 0.0],
            )
            .unwrap(),
            has_prior_focal_length: true,
        }
    }

    pub(crate) fn pinhole() -> DbCamera {
        DbCamera {
            camera_id: 1,
            camera: Camera::new(
                CameraModelId::Pinhole,
                640,
                480,
                vec![500.0, 500.0, 320.0, 240.0],
            )
            .unwrap(),
            has_prior_focal_length: true,
        }
    }

    /// Keypoints of `n` true correspondences (first) and `n_out` random ones, and the true pose.
    pub(crate) fn scene(
        kind: Kind,
        cam: &Camera,
        n: usize,
        n_out: usize,
        seed: u64,
    ) -> (
        Keypoints,
        Keypoints,
        Matches,
        UnitQuaternion<f64>,
        Vector3<f64>,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = UnitQuaternion::from_euler_angles(0.05, -0.12, 0.08);
        let t = match kind {
            Kind::Rotation => Vector3::zeros(),
            _ => Vector3::new(0.6, -0.2, 0.3).normalize(),
        };
        let (mut p1, mut p2) = (Vec::new(), Vec::new());
        let inside = |p: &Vector2<f64>| p.x > 0.0 && p.y > 0.0 && p.x < 640.0 && p.y < 480.0;
        while p1.len() < n {
            let x = Vector3::new(
                rng.random_range(-2.5..2.5),
                rng.random_range(-2.0..2.0),
                rng.random_range(1.0..6.0),
            );
            let x = match kind {
                Kind::Plane => Vector3::new(x.x, x.y, 4.0 + 0.3 * x.x - 0.2 * x.y),
                _ => x,
            };
            let y = r * x + t;
            let (Some(a), Some(b)) = (cam.project(&x), cam.project(&y)) else {
                continue;
            };
            if inside(&a) && inside(&b) {
                p1.push([a.x as f32, a.y as f32]);
                p2.push([b.x as f32, b.y as f32]);
            }
        }
        for _ in 0..n_out {
            p1.push([rng.random_range(1.0..639.0), rng.random_range(1.0..479.0)]);
            p2.push([rng.random_range(1.0..639.0), rng.random_range(1.0..479.0)]);
        }
        let m: Matches = (0..(n + n_out) as u32).map(|i| [i, i]).collect();
        (Keypoints::from_xy(&p1), Keypoints::from_xy(&p2), m, r, t)
    }

    #[test]
    fn general_fisheye_and_pinhole_pairs_are_calibrated() {
        for (cam, seed) in [(fisheye(), 1u64), (pinhole(), 2)] {
            let (k1, k2, m, r, t) = scene(Kind::General, &cam.camera, 300, 300, seed);
            let v =
                verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 7).unwrap();
            let g = &v.geometry;
            assert_eq!(g.config, TwoViewConfig::Calibrated);
            let pose = g.cam2_from_cam1.as_ref().unwrap();
            let err = pose.rotation.angle_to(&r);
            assert!(err < 1e-3, "rotation error {err}");
            assert!(pose.translation.dot(&t) > 0.999);
            let true_inl = g.inlier_matches.iter().filter(|m| m[0] < 300).count();
            assert!(true_inl >= 295, "{true_inl}");
            assert!(g.inlier_matches.len() - true_inl < 30);
            // Stored F is the pixel-space equivalent of E for the pinhole camera.
            if cam.camera.model == CameraModelId::Pinhole {
                let f = g.f.unwrap();
                for mm in g.inlier_matches.iter().filter(|m| m[0] < 300).take(20) {
                    let a = k1.xy(mm[0] as usize);
                    let b = k2.xy(mm[1] as usize);
                    let s = endosfm_estimators::sampson_error_sq(
                        &f,
                        &Vector2::new(a[0] as f64, a[1] as f64),
                        &Vector2::new(b[0] as f64, b[1] as f64),
                    );
                    assert!(s < 0.01, "{s}");
                }
            }
        }
    }

    #[test]
    fn rotation_is_panoramic_and_plane_is_planar() {
        let cam = pinhole();
        let (k1, k2, m, r, _) = scene(Kind::Rotation, &cam.camera, 200, 100, 3);
        let v = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 1).unwrap();
        assert_eq!(v.geometry.config, TwoViewConfig::Panoramic);
        let pose = v.geometry.cam2_from_cam1.unwrap();
        assert!(pose.rotation.angle_to(&r) < 1e-3);
        assert!(pose.translation.norm() == 0.0);
        let (k1, k2, m, r, _) = scene(Kind::Plane, &cam.camera, 200, 100, 4);
        let v = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 1).unwrap();
        assert_eq!(v.geometry.config, TwoViewConfig::Planar);
        assert!(v.geometry.h.is_some());
        let _ = r;
    }

    #[test]
    fn panoramic_test_is_colmaps() {
        let r = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.3);
        // Any scale and sign of a rotation is a rotation.
        let h = r.to_rotation_matrix().into_inner() * -2.5;
        let got = homography_rotation(&h, 1e-3).unwrap();
        assert!(got.angle_to(&r) < 1e-12);
        // A plane 1 m away seen after a 5 mm translation: HᵀH − I has entries of about 5e-3.
        let n = Vector3::new(0.0, 0.0, 1.0);
        let t = Vector3::new(0.005, 0.0, 0.0);
        let planar = r.to_rotation_matrix().into_inner() + t * n.transpose();
        assert!(homography_rotation(&planar, 1e-3).is_none());
        // 0.1 mm: within COLMAP's 1e-3, so PANORAMIC there and here.
        let near = r.to_rotation_matrix().into_inner() + t * 0.02 * n.transpose();
        assert!(homography_rotation(&near, 1e-3).is_some());
    }

    #[test]
    fn degenerate_and_bad_input() {
        let cam = pinhole();
        let (k1, k2, m, _, _) = scene(Kind::General, &cam.camera, 10, 0, 5);
        let v = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 1).unwrap();
        assert_eq!(v.geometry.config, TwoViewConfig::Degenerate);
        assert!(v.geometry.inlier_matches.is_empty());
        let bad = vec![[0u32, 99u32]];
        let e = verify_pair(
            &cam,
            &k1,
            &cam,
            &k2,
            &bad,
            None,
            &VerifyOptions::default(),
            1,
        )
        .unwrap_err();
        assert!(e.to_string().contains("match 0 = (0, 99)"), "{e}");
        // Only noise: no geometry. (With several hundred random matches an F with 7 degrees of
        // freedom finds 15 chance inliers at 3 px, in COLMAP too; 80 stay below that.)
        let (k1, k2, m, _, _) = scene(Kind::General, &cam.camera, 0, 80, 6);
        let v = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 1).unwrap();
        assert_eq!(v.geometry.config, TwoViewConfig::Degenerate);
    }

    #[test]
    fn progressive_sampling_ranked_by_quality_finds_the_pose() {
        // 150 true correspondences and 450 random matches (25 % inliers); the quality ranks 120 of
        // the true ones first, as descriptor similarity tends to.
        let cam = pinhole();
        let (k1, k2, m, r, t) = scene(Kind::General, &cam.camera, 150, 450, 9);
        let quality: Vec<f32> = (0..m.len())
            .map(|i| if i < 120 { 1.0 - i as f32 * 1e-3 } else { 0.5 })
            .collect();
        let ranked = VerifyOptions {
            progressive_sampling: true,
            ..Default::default()
        };
        let v = verify_pair(&cam, &k1, &cam, &k2, &m, Some(&quality), &ranked, 4).unwrap();
        let g = &v.geometry;
        assert_eq!(g.config, TwoViewConfig::Calibrated);
        // All 150 true matches are inliers, with the 7 random ones that fall within 3 px of the
        // true epipolar lines; they pull the pose by 0.1°, by uniform sampling too.
        let pose = g.cam2_from_cam1.as_ref().unwrap();
        assert!(pose.rotation.angle_to(&r) < 3e-3);
        assert!(pose.translation.dot(&t) > 0.999);
        assert_eq!(g.inlier_matches.iter().filter(|m| m[0] < 150).count(), 150);
        // The inliers keep the order of the matches.
        assert!(g.inlier_matches.windows(2).all(|w| w[0][0] < w[1][0]));
        // Same seed, same result; uniform sampling finds the same inliers.
        let again = verify_pair(&cam, &k1, &cam, &k2, &m, Some(&quality), &ranked, 4).unwrap();
        assert_eq!(v, again);
        let uniform = verify_pair(&cam, &k1, &cam, &k2, &m, None, &ranked, 4).unwrap();
        let true_inliers = |v: &Verification| {
            v.geometry
                .inlier_matches
                .iter()
                .filter(|m| m[0] < 150)
                .count()
        };
        assert!(true_inliers(&uniform).abs_diff(true_inliers(&v)) <= 2);
        let uniform_pose = uniform.geometry.cam2_from_cam1.unwrap();
        assert!(uniform_pose.rotation.angle_to(&pose.rotation) < 1e-3);
        // A quality per match or none.
        assert!(verify_pair(&cam, &k1, &cam, &k2, &m, Some(&quality[1..]), &ranked, 4).is_err());
    }

    #[test]
    fn deterministic_for_a_seed() {
        let cam = fisheye();
        let (k1, k2, m, _, _) = scene(Kind::General, &cam.camera, 200, 200, 8);
        let a = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 3).unwrap();
        let b = verify_pair(&cam, &k1, &cam, &k2, &m, None, &VerifyOptions::default(), 3).unwrap();
        assert_eq!(a, b);
    }
}
