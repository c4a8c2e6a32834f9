//! The paper's matching metrics (E-SuperPoint, Tables 1–3) on a verified run ([`MetricsInput`],
//! read from a database by `endosfm-controllers`).
//!
//! Per run: features per image; inliers per matched pair (0 for pairs that failed); % of a 16x16
//! grid over each image with at least one inlier (mean over both images of every pair);
//! "pGT Inl.": inliers within 3 px (angular error x mean focal length) of the epipolar geometry of
//! a reference relative pose; rotation error of the verified pose against the reference at the
//! 10/20/30/40/50th percentiles and the % of pairs under 30° (pairs without a pose count as
//! failures, i.e. 180°). "w/o S" repeats everything after dropping keypoints on specular pixels
//! and re-verifying the remaining raw matches with the same options and seeds.

use std::collections::HashMap;

use endosfm_colmap::{
    DbCamera, DbImage, Keypoints, Matches, Reconstruction, TwoViewConfig, TwoViewGeometry,
};
use endosfm_estimators::angular_epipolar_error_sq;
use endosfm_geometry::stats::percentile_sorted;
use endosfm_geometry::Rigid3;

use crate::error::MatchError;
use crate::verify::{keypoint_ray, verify_pair, VerifyOptions};

/// Grid cells per side for the coverage metric.
pub const GRID: usize = 16;
/// The rotation-error percentiles reported.
pub const PERCENTILES: [f64; 5] = [10.0, 20.0, 30.0, 40.0, 50.0];

/// One column of the metrics table.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MatchMetrics {
    /// Images considered.
    pub num_images: usize,
    /// Matched pairs considered.
    pub num_pairs: usize,
    /// Mean keypoints per image.
    pub features_per_image: f64,
    /// Mean verified inliers per matched pair.
    pub inliers_per_pair: f64,
    /// Mean % of the 16x16 grid cells with at least one inlier.
    pub grid_coverage_pct: f64,
    /// Mean inliers consistent with the reference pose (None without a reference).
    pub pgt_inliers_per_pair: Option<f64>,
    /// Rotation error percentiles in degrees (10, 20, 30, 40, 50).
    pub rotation_error_deg: Option<[f64; 5]>,
    /// % of pairs with rotation error under 30°.
    pub rotation_under_30_pct: Option<f64>,
}

/// The "all features" column and, when specular flags were given, the "w/o S" column.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MetricsReport {
    /// With all features.
    pub all: MatchMetrics,
    /// Without features on specular pixels.
    pub without_specular: Option<MatchMetrics>,
}

/// Reference poses (`cam_from_world`) by image name.
pub fn reference_poses(model: &Reconstruction) -> HashMap<String, Rigid3> {
    model
        .images()
        .values()
        .filter_map(|im| im.cam_from_world.as_ref().map(|p| (im.name.clone(), *p)))
        .collect()
}

/// A verified run as the metrics read it.
#[derive(Debug, Clone, Default)]
pub struct MetricsInput {
    /// Every image.
    pub images: Vec<DbImage>,
    /// Every camera.
    pub cameras: Vec<DbCamera>,
    /// Keypoints by image id (an image without an entry has none).
    pub keypoints: HashMap<u32, Keypoints>,
    /// The matched pairs, ((smaller id, larger id), raw matches): the pairs evaluated.
    pub matches: Vec<((u32, u32), Matches)>,
    /// The verified geometries by pair (a matched pair without one counts as failed).
    pub geometries: HashMap<(u32, u32), TwoViewGeometry>,
}

/// Per-keypoint specular flags of one image: gray value (0..1, mean of RGB) above `threshold`
/// at the keypoint's pixel of `gray`.
pub fn specular_flags(
    keypoints: &Keypoints,
    gray: &image::ImageBuffer<image::Luma<f32>, Vec<f32>>,
    threshold: f32,
) -> Vec<bool> {
    keypoints
        .iter_xy()
        .map(|[x, y]| {
            // COLMAP coordinates: pixel (c, r) spans [c, c+1) x [r, r+1).
            let (c, r) = (x.floor(), y.floor());
            c >= 0.0
                && r >= 0.0
                && (c as u32) < gray.width()
                && (r as u32) < gray.height()
                && gray.get_pixel(c as u32, r as u32).0[0] > threshold
        })
        .collect()
}

/// % of `GRID x GRID` cells of a `width x height` image containing at least one of `points`.
pub fn grid_coverage(points: &[[f32; 2]], width: u64, height: u64) -> f64 {
    if width == 0 || height == 0 {
        return 0.0;
    }
    let mut cells = [false; GRID * GRID];
    for &[x, y] in points {
        if x < 0.0 || y < 0.0 || x as f64 >= width as f64 || y as f64 >= height as f64 {
            continue;
        }
        let cx = ((x as f64) * GRID as f64 / width as f64) as usize;
        let cy = ((y as f64) * GRID as f64 / height as f64) as usize;
        cells[cy.min(GRID - 1) * GRID + cx.min(GRID - 1)] = true;
    }
    100.0 * cells.iter().filter(|&&c| c).count() as f64 / (GRID * GRID) as f64
}

struct PairInput<'a> {
    ids: (u32, u32),
    geometry: Option<&'a TwoViewGeometry>,
}

/// Computes the metrics of `input` (its matches define the pairs, its geometries the verified
/// inliers and poses). `reference` maps image names to reference poses; `specular` (per image
/// id, per keypoint) enables the "w/o S" column, re-verified with `verify` and `seed` as
/// `endosfm match` does.
pub fn evaluate_matches(
    input: MetricsInput,
    reference: Option<&HashMap<String, Rigid3>>,
    specular: Option<&HashMap<u32, Vec<bool>>>,
    verify: &VerifyOptions,
    seed: u64,
) -> Result<MetricsReport, MatchError> {
    let MetricsInput {
        images,
        cameras,
        keypoints: mut given_keypoints,
        matches: raw,
        geometries: geoms,
    } = input;
    let cameras: HashMap<u32, DbCamera> = cameras.into_iter().map(|c| (c.camera_id, c)).collect();
    let mut kps: HashMap<u32, Keypoints> = HashMap::new();
    let mut name_of = HashMap::new();
    let mut cam_of = HashMap::new();
    for im in &images {
        kps.insert(
            im.image_id,
            given_keypoints
                .remove(&im.image_id)
                .unwrap_or_else(|| Keypoints::from_xy(&[])),
        );
        name_of.insert(im.image_id, im.name.clone());
        let cam = cameras.get(&im.camera_id).ok_or_else(|| {
            MatchError::Invalid(format!(
                "image {} refers to missing camera {}",
                im.image_id, im.camera_id
            ))
        })?;
        cam_of.insert(im.image_id, cam.clone());
    }
    drop(given_keypoints);
    if let Some(((a, b), _)) = raw
        .iter()
        .find(|((a, b), _)| !kps.contains_key(a) || !kps.contains_key(b))
    {
        return Err(MatchError::Invalid(format!(
            "pair ({a}, {b}) has matches but image {} does not exist",
            if kps.contains_key(a) { b } else { a }
        )));
    }
    let pairs: Vec<PairInput> = raw
        .iter()
        .map(|(ids, _)| PairInput {
            ids: *ids,
            geometry: geoms.get(ids),
        })
        .collect();
    let ctx = Ctx {
        kps: &kps,
        name_of: &name_of,
        cam_of: &cam_of,
        reference,
        verify,
    };
    let all = ctx.column(&pairs, None);
    let without_specular = match specular {
        None => None,
        Some(flags) => {
            let ok = |id: u32, k: u32| -> bool {
                !flags
                    .get(&id)
                    .and_then(|f| f.get(k as usize))
                    .copied()
                    .unwrap_or(false)
            };
            // Re-verify the non-specular raw matches.
            let mut regeoms = Vec::with_capacity(raw.len());
            for ((a, b), m) in &raw {
                let kept: Vec<[u32; 2]> = m
                    .iter()
                    .copied()
                    .filter(|x| ok(*a, x[0]) && ok(*b, x[1]))
                    .collect();
                let v = verify_pair(
                    &cam_of[a],
                    &kps[a],
                    &cam_of[b],
                    &kps[b],
                    &kept,
                    None,
                    verify,
                    crate_pair_seed(seed, *a, *b),
                )?;
                regeoms.push(((*a, *b), v.geometry));
            }
            let pairs: Vec<PairInput> = regeoms
                .iter()
                .map(|(ids, g)| PairInput {
                    ids: *ids,
                    geometry: Some(g),
                })
                .collect();
            Some(ctx.column(&pairs, Some(flags)))
        }
    };
    Ok(MetricsReport {
        all,
        without_specular,
    })
}

fn crate_pair_seed(seed: u64, a: u32, b: u32) -> u64 {
    crate::pipeline::pair_seed(seed, a, b)
}

struct Ctx<'a> {
    kps: &'a HashMap<u32, Keypoints>,
    name_of: &'a HashMap<u32, String>,
    cam_of: &'a HashMap<u32, DbCamera>,
    reference: Option<&'a HashMap<String, Rigid3>>,
    verify: &'a VerifyOptions,
}

impl Ctx<'_> {
    fn column(
        &self,
        pairs: &[PairInput],
        specular: Option<&HashMap<u32, Vec<bool>>>,
    ) -> MatchMetrics {
        let n_img = self.kps.len();
        let feats: usize = self
            .kps
            .iter()
            .map(|(id, k)| match specular.and_then(|s| s.get(id)) {
                Some(f) => (0..k.len())
                    .filter(|&i| !f.get(i).copied().unwrap_or(false))
                    .count(),
                None => k.len(),
            })
            .sum();
        let mut inl_sum = 0usize;
        let mut grid_sum = 0.0;
        let mut pgt_sum = 0usize;
        let mut rot_err = Vec::new();
        let mut have_ref_pairs = 0usize;
        for p in pairs {
            let (a, b) = p.ids;
            let (ka, kb) = (&self.kps[&a], &self.kps[&b]);
            let g = p.geometry.filter(|g| {
                !matches!(
                    g.config,
                    TwoViewConfig::Degenerate | TwoViewConfig::Undefined
                )
            });
            let inliers: &[[u32; 2]] = g.map_or(&[], |g| &g.inlier_matches);
            inl_sum += inliers.len();
            let (ca, cb) = (&self.cam_of[&a], &self.cam_of[&b]);
            let pa: Vec<[f32; 2]> = inliers.iter().map(|m| ka.xy(m[0] as usize)).collect();
            let pb: Vec<[f32; 2]> = inliers.iter().map(|m| kb.xy(m[1] as usize)).collect();
            grid_sum += 0.5
                * (grid_coverage(&pa, ca.camera.width, ca.camera.height)
                    + grid_coverage(&pb, cb.camera.width, cb.camera.height));
            let Some(reference) = self.reference else {
                continue;
            };
            let (Some(ra), Some(rb)) = (
                reference.get(&self.name_of[&a]),
                reference.get(&self.name_of[&b]),
            ) else {
                continue;
            };
            have_ref_pairs += 1;
            let rel = rb.compose(&ra.inverse());
            let f = 0.5 * (ca.camera.mean_focal_length() + cb.camera.mean_focal_length());
            let t = rel.translation;
            if t.norm() > 1e-12 {
                let pose = endosfm_estimators::RelativePose {
                    rotation: rel.rotation,
                    translation: t / t.norm(),
                };
                let e = pose.essential();
                let t2 = (self.verify.max_error_px / f).powi(2);
                pgt_sum += inliers
                    .iter()
                    .filter(|m| {
                        match (
                            keypoint_ray(&ca.camera, ka, m[0] as usize),
                            keypoint_ray(&cb.camera, kb, m[1] as usize),
                        ) {
                            (Some(x1), Some(x2)) => angular_epipolar_error_sq(&e, &x1, &x2) <= t2,
                            _ => false,
                        }
                    })
                    .count();
            }
            let err = match g.and_then(|g| g.cam2_from_cam1.as_ref()) {
                Some(est) => endosfm_geometry::rotation_angle_between(&est.rotation, &rel.rotation)
                    .to_degrees(),
                None => 180.0,
            };
            rot_err.push(err);
        }
        rot_err.sort_by(f64::total_cmp);
        let np = pairs.len();
        let mean = |s: f64, n: usize| if n == 0 { 0.0 } else { s / n as f64 };
        let has_ref = self.reference.is_some();
        MatchMetrics {
            num_images: n_img,
            num_pairs: np,
            features_per_image: mean(feats as f64, n_img),
            inliers_per_pair: mean(inl_sum as f64, np),
            grid_coverage_pct: mean(grid_sum, np),
            pgt_inliers_per_pair: has_ref.then(|| mean(pgt_sum as f64, have_ref_pairs)),
            rotation_error_deg: (has_ref && !rot_err.is_empty())
                .then(|| PERCENTILES.map(|p| percentile_sorted(&rot_err, p))),
            rotation_under_30_pct: (has_ref && !rot_err.is_empty()).then(|| {
                100.0 * rot_err.iter().filter(|&&e| e < 30.0).count() as f64 / rot_err.len() as f64
            }),
        }
    }
}

fn rows(m: &MatchMetrics) -> Vec<(String, String)> {
    let o = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
    let mut r = vec![
        ("images".to_string(), m.num_images.to_string()),
        ("pairs".to_string(), m.num_pairs.to_string()),
        (
            "features/image".to_string(),
            format!("{:.1}", m.features_per_image),
        ),
        (
            "inliers/pair".to_string(),
            format!("{:.1}", m.inliers_per_pair),
        ),
        (
            "grid coverage %".to_string(),
            format!("{:.2}", m.grid_coverage_pct),
        ),
        ("pGT inl./pair".to_string(), o(m.pgt_inliers_per_pair)),
    ];
    for (i, p) in PERCENTILES.iter().enumerate() {
        r.push((
            format!("rot. err. p{p:.0} (deg)"),
            o(m.rotation_error_deg.map(|v| v[i])),
        ));
    }
    r.push((
        "rot. err. < 30 deg %".to_string(),
        o(m.rotation_under_30_pct),
    ));
    r
}

impl MetricsReport {
    /// An aligned text table: one row per metric, columns "all" and (if present) "w/o S".
    pub fn to_text(&self) -> String {
        let a = rows(&self.all);
        let s = self.without_specular.as_ref().map(rows);
        let mut out = format!("{:<24} {:>12}", "metric", "all");
        if s.is_some() {
            out += &format!(" {:>12}", "w/o S");
        }
        out.push('\n');
        for (i, (k, v)) in a.iter().enumerate() {
            out += &format!("{k:<24} {v:>12}");
            if let Some(s) = &s {
                out += &format!(" {:>12}", s[i].1);
            }
            out.push('\n');
        }
        out
    }

    /// CSV with header `metric,all[,without_specular]`.
    pub fn to_csv(&self) -> String {
        let a = rows(&self.all);
        let s = self.without_specular.as_ref().map(rows);
        let mut out = String::from("metric,all");
        if s.is_some() {
            out += ",without_specular";
        }
        out.push('\n');
        for (i, (k, v)) in a.iter().enumerate() {
            out += &format!("{k},{v}");
            if let Some(s) = &s {
                out += &format!(",{}", s[i].1);
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_coverage_by_hand() {
        // 160x160 image: 10 px cells. Points in cells (0,0), (0,0), (15,15), (3,2): 3 of 256.
        let pts = [
            [0.5, 0.5],
            [9.9, 9.9],
            [159.0, 159.0],
            [35.0, 25.0],
            [-1.0, 3.0],
        ];
        assert!((grid_coverage(&pts, 160, 160) - 300.0 / 256.0).abs() < 1e-12);
        assert_eq!(grid_coverage(&pts, 0, 160), 0.0);
    }
}
