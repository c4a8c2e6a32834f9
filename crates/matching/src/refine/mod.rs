//! Sub-pixel refinement of matched keypoints by patch alignment, between verification and mapping.
//!
//! Why: a learned detector localises a keypoint on its own pixel grid, so the error depends on the
//! scale at which the surface is seen. In forward motion along the colon that error changes sign
//! with the zoom between two frames and integrates into scale drift (docs/BENCHMARKS.md, "The hard
//! scene"). Aligning image patches under an affine warp is not biased by the zoom.
//!
//! How, per verified pair (earlier frame a, later frame b) and inlier match: the patch around a's
//! keypoint is aligned in b (inverse-compositional Lucas-Kanade with an affine warp and a gain and
//! offset per patch, for the light that moves with the scope), starting at b's keypoint with the
//! affine of the neighbouring matches. An alignment that converges is one linear constraint on the
//! two keypoints' displacements, `δ_b - A δ_a = b* - b` (A the aligned affine, b* where a's keypoint
//! lands). All constraints of all images are solved together by least squares with a small pull
//! towards zero displacement (a track may move as a whole: its gauge), by preconditioned conjugate
//! gradients; constraints that disagree with the solution are dropped once and the system is solved
//! again. Each keypoint then moves once, so every pair and the mapper see one refined position, as
//! COLMAP's database model (one position per keypoint) requires. The idea is the keypoint adjustment
//! of pixel-perfect SfM (Lindenberger et al., ICCV 2021), here on image intensities.
//!
//! The stage itself on in-memory pairs and keypoints (frame streaming, the solve, filtering) is in
//! `stage`; this module holds the alignment and the displacement solver. The database reads and
//! the one write transaction are `endosfm-controllers`' refine.
//!
//! Frames are streamed in decode order and kept only until their last pair has been aligned (or
//! for at most [`RefineOptions::max_frame_gap`] further frames), so memory does not grow with the
//! video; pairs further apart keep their keypoints' constraints from other pairs only.

use std::collections::HashMap;

use image::GrayImage;
use nalgebra::{SMatrix, SVector, Vector2, Vector6};
use rayon::prelude::*;

use crate::MatchError;

mod stage;
mod warp;
pub use stage::{pairs_to_refine, refine_pairs, RefineInput, Refinement};

/// An error of the frame source, passed through unchanged.
pub type FrameError = Box<dyn std::error::Error + Send + Sync>;

/// Settings of [`refine_pairs`].
#[derive(Debug, Clone, PartialEq)]
pub struct RefineOptions {
    /// Half-size of the aligned patch in pixels (the patch has 2r+1 pixels a side).
    pub patch_radius: usize,
    /// Gauss-Newton iterations per alignment.
    pub max_iterations: usize,
    /// Alignments that move b's keypoint further, and keypoints whose solved displacement is
    /// larger, are left out (pixels).
    pub max_shift: f32,
    /// Minimum normalised cross-correlation of the aligned patches.
    pub min_ncc: f32,
    /// A frame is kept for pairs with at most this many later frames of the stream.
    pub max_frame_gap: usize,
    /// Weight of the pull of each keypoint towards zero displacement, relative to one constraint.
    pub regularization: f64,
    /// Constraints whose residual after the first solve exceeds this (pixels) are dropped.
    pub max_constraint_residual: f32,
    /// Patches with a pixel at or above this gray level (specular highlights, which move with the
    /// light rather than the surface) are not aligned.
    pub saturation: u8,
    /// Minimum texture: the smaller eigenvalue of the patch's mean gradient structure tensor
    /// (gray levels² per pixel²).
    pub min_texture: f32,
    /// Estimate the patch's affine too (6 parameters) rather than only its position under the
    /// affine of the neighbouring matches. Needs strong texture: on weakly textured mucosa the
    /// affine is poorly constrained by one patch and most alignments wander off.
    pub estimate_affine: bool,
    /// Remove from each verified pair the inlier matches that could not be confirmed by patch
    /// alignment (misaligned, textureless, specular, inconsistent): their keypoints keep the
    /// detector's bias and errors of a pixel or more, which is what drifts.
    pub drop_unconfirmed: bool,
    /// A pair with fewer confirmed matches than this keeps all its inliers when the pairs with at
    /// least this many do not connect its two images otherwise, so that a stretch of weak
    /// texture, fast motion or dropped frames still registers in one model.
    pub min_confirmed_matches: usize,
    /// An image with fewer confirmed matches than this over all its pairs keeps all its pairs
    /// whole.
    pub min_image_confirmed: usize,
    /// Only the pairs whose two images are both named here are aligned and filtered (the
    /// keyframes the mapper builds the model from); every other pair keeps its detections and
    /// inliers. `None`: every verified pair.
    pub only_images: Option<std::collections::BTreeSet<String>>,
    /// The images the mapper builds the model from (the fast preset's keyframes). The mapper
    /// sees no pair with another image, so the rules that keep pairs whole
    /// ([`Self::min_confirmed_matches`], [`Self::min_image_confirmed`]) judge a pair of two
    /// mapped images by the pairs among mapped images alone; other pairs (a localised frame and
    /// a keyframe) by all pairs. `None`: every image is mapped.
    pub mapped_images: Option<std::collections::BTreeSet<String>>,
    /// A pair left whole keeps the inliers of a new verification of its inliers at this
    /// threshold (pixels, on the refined keypoints; 0: as verified). Its unconfirmed inliers
    /// carry the detector's error and near misses along folds, which the match stage's 3 px
    /// admit: on `long`'s turn a third of them lie over 2 px from the true epipolar line, and a
    /// model through those pairs bent by 6-15° (docs/BENCHMARKS.md, "Pairs kept whole"). A pair
    /// that two calibrated cameras see explained by a fundamental matrix alone keeps its
    /// confirmed inliers only; one whose new verification keeps fewer than
    /// [`Self::min_confirmed_matches`] stays as it was.
    pub whole_pair_max_error_px: f64,
    /// The new verification of a pair left whole counts it explained by an essential matrix
    /// (CALIBRATED, keeping E's inliers) when E's inliers reach this fraction of F's
    /// (COLMAP's `min_E_F_inlier_ratio`, 0.95, by default). At 1 px on keypoints with a pixel
    /// of noise F's two extra degrees of freedom absorb part of the noise: true pairs on
    /// memory_2000's wall-facing stretch and `long`'s last frames reach 0.74-0.94 and, judged
    /// F-only, kept 2-5 % of their inliers, and the model split there. Wrong far pairs reach
    /// 0.51-0.84, so a lower ratio suits pairs already checked otherwise (the fast preset's
    /// keyframe chain check, docs/BENCHMARKS.md, "A blur window centred on the frame").
    pub whole_pair_min_e_f_ratio: f64,
    /// Seed of the new verifications' RANSAC (per pair, as the match stage derives it).
    pub seed: u64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            patch_radius: 6,
            max_iterations: 40,
            max_shift: 2.0,
            min_ncc: 0.8,
            max_frame_gap: 64,
            regularization: 0.01,
            max_constraint_residual: 0.5,
            saturation: 250,
            min_texture: 2.0,
            estimate_affine: false,
            drop_unconfirmed: true,
            min_confirmed_matches: 30,
            min_image_confirmed: 300,
            only_images: None,
            mapped_images: None,
            whole_pair_max_error_px: 1.0,
            whole_pair_min_e_f_ratio: 0.95,
            seed: 0,
        }
    }
}

impl RefineOptions {
    /// Checks the settings, naming the first bad one.
    pub fn validate(&self) -> Result<(), MatchError> {
        let bad = |what: &str| Err(MatchError::Invalid(format!("refine options: {what}")));
        if !(1..=32).contains(&self.patch_radius) {
            return bad("patch radius must be 1..=32 pixels");
        }
        if self.max_iterations == 0 {
            return bad("max iterations must be at least 1");
        }
        if !(self.whole_pair_max_error_px >= 0.0 && self.whole_pair_max_error_px.is_finite()) {
            return bad("the whole pairs' verification threshold must be 0 or more pixels");
        }
        if !(0.0..=1.0).contains(&self.whole_pair_min_e_f_ratio) {
            return bad("the whole pairs' E/F inlier ratio must be in 0..=1");
        }
        if !(self.max_shift > 0.0 && self.max_shift.is_finite()) {
            return bad("max shift must be a positive number of pixels");
        }
        if !(-1.0..=1.0).contains(&self.min_ncc) {
            return bad("min NCC must be in -1..=1");
        }
        if !(self.regularization > 0.0 && self.regularization.is_finite()) {
            return bad("regularization must be positive");
        }
        if !(self.max_constraint_residual > 0.0) {
            return bad("max constraint residual must be positive");
        }
        Ok(())
    }
}

/// What a refinement run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RefineSummary {
    /// Images of the database.
    pub images: usize,
    /// Images whose frame the stream delivered.
    pub images_decoded: usize,
    /// Images in a verified pair whose frame the stream never delivered (by name, in id order):
    /// their keypoints stay as detected and their pairs unaligned.
    pub images_missing: Vec<String>,
    /// Verified pairs of the database.
    pub pairs: usize,
    /// Verified pairs whose inliers were aligned.
    pub pairs_aligned: usize,
    /// Verified pairs not aligned because the earlier frame had left the window of held frames.
    pub pairs_out_of_window: usize,
    /// Inlier matches of the aligned pairs.
    pub matches: u64,
    /// Alignments that converged and passed the checks (constraints of the solve).
    pub alignments: u64,
    /// Why the other matches were not aligned, by reason.
    pub rejections: std::collections::BTreeMap<Rejection, u64>,
    /// Pairs whose unconfirmed inliers were removed, and how many were removed.
    pub pairs_filtered: usize,
    /// Pairs left whole because they alone connect their images (see
    /// [`RefineOptions::min_confirmed_matches`]).
    pub pairs_bridging: usize,
    /// Images with too little confirmed support (see [`RefineOptions::min_image_confirmed`]).
    pub images_weak: usize,
    /// Further pairs left whole because one of their images is weak.
    pub pairs_weak_image: usize,
    /// Unconfirmed inlier matches removed from the filtered pairs, over all of them.
    pub matches_dropped: u64,
    /// Pairs left whole whose inliers were verified again at
    /// [`RefineOptions::whole_pair_max_error_px`], and the matches that verification removed.
    pub pairs_reverified: usize,
    /// See [`Self::pairs_reverified`].
    pub matches_reverified_out: u64,
    /// Pairs left whole whose new verification found only a fundamental matrix for calibrated
    /// cameras: they keep their confirmed inliers alone, and the others count in
    /// [`Self::matches_dropped`].
    pub pairs_whole_unverified: usize,
    /// Constraints in the final solve.
    pub constraints_used: u64,
    /// Keypoints that moved.
    pub keypoints_moved: u64,
    /// Keypoints whose solved displacement exceeded the maximum (left as detected).
    pub keypoints_rejected: u64,
    /// Median displacement of the moved keypoints (pixels).
    pub shift_median_px: f64,
    /// 95th percentile of the displacement of the moved keypoints (pixels).
    pub shift_p95_px: f64,
    /// RMS of the constraints' residuals with the keypoints as detected (pixels).
    pub residual_rms_before_px: f64,
    /// RMS of the constraints' residuals after refinement (pixels).
    pub residual_rms_after_px: f64,
    /// Conjugate-gradient iterations of the solves, summed over the components.
    pub solver_iterations: usize,
    /// Independent problems the constraints fall into (connected components: tracks).
    pub components: usize,
    /// Keypoints of the largest component.
    pub largest_component: usize,
    /// Wall-clock seconds of decoding and patch alignment.
    pub align_s: f64,
    /// Wall-clock seconds of the displacement solves (with their outlier passes).
    pub solve_s: f64,
}

/// A patch of `a` found in `b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// Where a's point lands in b (COLMAP pixel coordinates).
    pub position: [f32; 2],
    /// The local affine d(position in b) / d(position in a), row-major.
    pub affine: [f32; 4],
    /// Normalised cross-correlation of the aligned patches.
    pub ncc: f32,
}

/// A gray image as f32 levels (0-255), converted once per frame: the alignment samples each pixel
/// of a patch ten to forty times, so converting on every sample cost more than the 4 bytes per
/// pixel of the frames held for later partners (1.2 MB at 640x480).
pub struct Intensity {
    width: usize,
    height: usize,
    levels: Vec<f32>,
}

impl From<&GrayImage> for Intensity {
    fn from(img: &GrayImage) -> Self {
        Intensity {
            width: img.width() as usize,
            height: img.height() as usize,
            levels: img.as_raw().iter().map(|&v| v as f32).collect(),
        }
    }
}

/// Bilinear sample at COLMAP coordinates (the centre of pixel (0, 0) is (0.5, 0.5)); None outside.
#[inline(always)]
fn sample(img: &Intensity, x: f32, y: f32) -> Option<f32> {
    let (w, h) = (img.width, img.height);
    let fx = x - 0.5;
    let fy = y - 0.5;
    if !(fx >= 0.0 && fy >= 0.0) {
        return None;
    }
    let (x0, y0) = (fx as usize, fy as usize);
    if x0 + 1 >= w || y0 + 1 >= h {
        return None;
    }
    let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
    let raw = &img.levels;
    let i = y0 * w + x0;
    let (p00, p01) = (raw[i], raw[i + 1]);
    let (p10, p11) = (raw[i + w], raw[i + w + 1]);
    let top = p00 + ax * (p01 - p00);
    let bottom = p10 + ax * (p11 - p10);
    Some(top + ay * (bottom - top))
}

/// Whether the pixel under COLMAP coordinates (x, y) is valid in `mask` (non-zero).
#[inline]
fn valid(mask: Option<&GrayImage>, x: f32, y: f32) -> bool {
    let Some(m) = mask else { return true };
    if !(x >= 0.0 && y >= 0.0) {
        return false;
    }
    let (px, py) = (x as u32, y as u32);
    px < m.width() && py < m.height() && m.get_pixel(px, py)[0] > 0
}

/// Why a patch was not aligned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    /// The patch (or its warp) leaves an image.
    Outside,
    /// It touches the invalid region of the mask.
    Masked,
    /// It has saturated (specular) pixels.
    Saturated,
    /// Too little texture to align.
    Flat,
    /// The alignment did not converge (or degenerated).
    Diverged,
    /// It converged (or was heading) further from b's keypoint than the maximum shift.
    Shift,
    /// The aligned patches correlate less than the minimum NCC.
    Ncc,
}

/// Aligns the patch of `a` around `pa` in `b`, starting at `pb` with the affine `affine`
/// (row-major, d b / d a). Fails when the patch leaves an image or the mask, is saturated or
/// textureless, or the alignment does not converge or fails the checks of `opts`. For many
/// alignments in the same images, convert them once (`Intensity`) and use `Template`, as the
/// stage does; the tests use this one-off form.
#[cfg(test)]
pub fn align_patch(
    a: &GrayImage,
    b: &GrayImage,
    mask: Option<&GrayImage>,
    pa: [f32; 2],
    pb: [f32; 2],
    affine: [f32; 4],
    opts: &RefineOptions,
) -> Result<Alignment, Rejection> {
    let (a, b) = (Intensity::from(a), Intensity::from(b));
    Template::new(&a, mask, pa, opts)?.align(&b, mask, pb, affine, opts)
}

/// Projects the steepest-descent images `sd` off the constant image and the template (mean and
/// norm given) and returns their Gauss-Newton matrix.
fn project_out<const D: usize>(
    sd: &mut [SVector<f64, D>],
    tmpl: &[f32],
    t_mean: f64,
    t_norm: f64,
) -> SMatrix<f64, D, D> {
    let nf = sd.len() as f64;
    let mut sd_mean = SVector::<f64, D>::zeros();
    let mut sd_t = SVector::<f64, D>::zeros();
    for (s, &t) in sd.iter().zip(tmpl) {
        sd_mean += s;
        sd_t += s * ((t as f64 - t_mean) / t_norm);
    }
    sd_mean /= nf;
    let mut hess = SMatrix::<f64, D, D>::zeros();
    for (s, &t) in sd.iter_mut().zip(tmpl) {
        *s -= sd_mean + sd_t * ((t as f64 - t_mean) / t_norm);
        hess += *s * s.transpose();
    }
    hess
}

/// Steps after which an alignment whose running correlation is below min_ncc minus the margin
/// is given up.
const HOPELESS_AFTER_STEPS: usize = 3;
const HOPELESS_NCC_MARGIN: f64 = 0.3;

/// The patch of an image around a keypoint, prepared for alignment in any other image: what
/// `align_patch` computes from `a` alone. The refine stage prepares one per keypoint and frame,
/// shared by all the keypoint's later partners.
pub struct Template {
    /// Gray levels of the (2r+1)² pixels, row by row.
    tmpl: Vec<f32>,
    /// Steepest-descent images, projected off gain and offset, and the Cholesky factor of their
    /// Gauss-Newton matrix: only the translation when the affine is held (the usual case).
    steepest: Steepest,
    t_mean: f64,
    /// sqrt(sum (t - t_mean)^2), for the running correlation.
    t_norm: f64,
}

enum Steepest {
    Translation(Vec<Vector2<f64>>, nalgebra::Cholesky<f64, nalgebra::U2>),
    Affine(
        Vec<Vector6<f64>>,
        Box<nalgebra::Cholesky<f64, nalgebra::U6>>,
    ),
}

impl Template {
    /// Prepares the patch of `a` around `pa`. Fails when it leaves the image or the mask, is
    /// saturated or textureless.
    pub fn new(
        a: &Intensity,
        mask: Option<&GrayImage>,
        pa: [f32; 2],
        opts: &RefineOptions,
    ) -> Result<Template, Rejection> {
        let r = opts.patch_radius as i32;
        let side = (2 * r + 1) as usize;
        let n = side * side;
        // Template, its gradient and the steepest-descent images at the identity warp.
        let mut tmpl = Vec::with_capacity(n);
        let sat = opts.saturation as f32;
        for v in -r..=r {
            for u in -r..=r {
                let (x, y) = (pa[0] + u as f32, pa[1] + v as f32);
                if !valid(mask, x, y) {
                    return Err(Rejection::Masked);
                }
                let t = sample(a, x, y).ok_or(Rejection::Outside)?;
                if t >= sat {
                    return Err(Rejection::Saturated);
                }
                tmpl.push(t);
            }
        }
        // The gradient is the difference of samples half a pixel to either side. Neighbouring
        // pixels share those samples (all lie at pa's sub-pixel phase), so each is taken once:
        // three samples per pixel instead of five.
        let half = |k: i32| k as f32 - 0.5;
        let mut across = Vec::with_capacity(side * (side + 1));
        for v in -r..=r {
            for k in -r..=r + 1 {
                let s = sample(a, pa[0] + half(k), pa[1] + v as f32);
                across.push(s.ok_or(Rejection::Outside)?);
            }
        }
        let mut down = Vec::with_capacity((side + 1) * side);
        for k in -r..=r + 1 {
            for u in -r..=r {
                let s = sample(a, pa[0] + u as f32, pa[1] + half(k));
                down.push(s.ok_or(Rejection::Outside)?);
            }
        }
        let mut gradients = Vec::with_capacity(n);
        let (mut gxx, mut gxy, mut gyy) = (0f64, 0f64, 0f64);
        for row in 0..side {
            for col in 0..side {
                let gx =
                    (across[row * (side + 1) + col + 1] - across[row * (side + 1) + col]) as f64;
                let gy = (down[(row + 1) * side + col] - down[row * side + col]) as f64;
                gxx += gx * gx;
                gxy += gx * gy;
                gyy += gy * gy;
                gradients.push([gx, gy]);
            }
        }
        let nf = n as f64;
        let (gxx, gxy, gyy) = (gxx / nf, gxy / nf, gyy / nf);
        let min_eig = 0.5 * (gxx + gyy) - (0.25 * (gxx - gyy).powi(2) + gxy * gxy).sqrt();
        if min_eig < opts.min_texture as f64 {
            return Err(Rejection::Flat);
        }
        // The gain and offset fitted per iteration remove the residual's components along the
        // constant image and the template; the steepest-descent images are projected off that
        // subspace too ("project out", Baker & Matthews 2004), else the steps fall short along the
        // affine parameters, which correlate with the template, and convergence is slow.
        let t_mean0 = tmpl.iter().map(|&t| t as f64).sum::<f64>() / nf;
        let t_norm = tmpl
            .iter()
            .map(|&t| (t as f64 - t_mean0).powi(2))
            .sum::<f64>()
            .sqrt();
        if t_norm <= 0.0 {
            return Err(Rejection::Flat);
        }
        // Only the translation when the affine is held at its start value (the translation's
        // entries are the same either way: the projection and the matrix are per component).
        let steepest = if opts.estimate_affine {
            let mut sd: Vec<Vector6<f64>> = gradients
                .iter()
                .enumerate()
                .map(|(k, &[gx, gy])| {
                    let (uf, vf) = ((k % side) as f64 - r as f64, (k / side) as f64 - r as f64);
                    // Translation (2), then the affine's rows (dx/du, dx/dv, dy/du, dy/dv).
                    Vector6::new(gx, gy, gx * uf, gx * vf, gy * uf, gy * vf)
                })
                .collect();
            let hess = project_out(&mut sd, &tmpl, t_mean0, t_norm);
            Steepest::Affine(sd, Box::new(hess.cholesky().ok_or(Rejection::Flat)?))
        } else {
            let mut sd: Vec<Vector2<f64>> = gradients.iter().map(|&g| Vector2::from(g)).collect();
            let hess = project_out(&mut sd, &tmpl, t_mean0, t_norm);
            Steepest::Translation(sd, hess.cholesky().ok_or(Rejection::Flat)?)
        };
        Ok(Template {
            tmpl,
            steepest,
            t_mean: t_mean0,
            t_norm,
        })
    }

    /// Aligns the template in `b`, starting at `pb` with the affine `affine` (row-major,
    /// d b / d a). Fails when the warped patch leaves `b` or the mask, or the alignment does not
    /// converge or fails the checks of `opts`.
    pub fn align(
        &self,
        b: &Intensity,
        mask: Option<&GrayImage>,
        pb: [f32; 2],
        affine: [f32; 4],
        opts: &RefineOptions,
    ) -> Result<Alignment, Rejection> {
        let r = opts.patch_radius as i32;
        let n = self.tmpl.len();
        let nf = n as f64;
        let sat = opts.saturation as f32;
        let (tmpl, t_mean) = (&self.tmpl, self.t_mean);

        // Warp: position in b = c + M u, for u the offset from pa in a.
        let mut c = [pb[0] as f64, pb[1] as f64];
        let mut m = affine.map(|v| v as f64);
        let mut warped = vec![0f32; n];
        let mut converged = false;
        for iter in 0..=opts.max_iterations {
            warp::sample_warped(b, c, m, r, &mut warped)?;
            if converged || iter == opts.max_iterations {
                break;
            }
            // Gain and offset that best map the warped patch onto the template.
            let w_mean = warped.iter().map(|&w| w as f64).sum::<f64>() / nf;
            let (mut cov, mut var) = (0f64, 0f64);
            for (&w, &t) in warped.iter().zip(tmpl) {
                let dw = w as f64 - w_mean;
                cov += dw * (t as f64 - t_mean);
                var += dw * dw;
            }
            if var <= 1e-9 {
                return Err(Rejection::Flat);
            }
            let gain = cov / var;
            if gain <= 0.0 {
                return Err(Rejection::Diverged);
            }
            // A patch that after a few steps still correlates far below the acceptance almost
            // never reaches it: on long's 120 frames, 0.05 % of the confirmed alignments are below
            // min_ncc - 0.3 at their third step, against a quarter of the failing ones, which
            // would otherwise run on (those that never converge, to the iteration cap).
            if iter >= HOPELESS_AFTER_STEPS
                && cov < (opts.min_ncc as f64 - HOPELESS_NCC_MARGIN) * var.sqrt() * self.t_norm
            {
                return Err(Rejection::Ncc);
            }
            let error = |w: f32, t: f32| gain * (w as f64 - w_mean) + t_mean - t as f64;
            let dp = match &self.steepest {
                Steepest::Translation(sd, chol) => {
                    let mut rhs = Vector2::<f64>::zeros();
                    for ((&w, &t), s) in warped.iter().zip(tmpl).zip(sd) {
                        rhs += s * error(w, t);
                    }
                    let t = chol.solve(&rhs);
                    Vector6::new(t[0], t[1], 0.0, 0.0, 0.0, 0.0)
                }
                Steepest::Affine(sd, chol) => {
                    let mut rhs = Vector6::<f64>::zeros();
                    for ((&w, &t), s) in warped.iter().zip(tmpl).zip(sd) {
                        rhs += s * error(w, t);
                    }
                    chol.solve(&rhs)
                }
            };
            // Compose with the inverse of the increment: M' = M (I + dA)^-1, c' = c - M' dt.
            let (a00, a01, a10, a11) = (1.0 + dp[2], dp[3], dp[4], 1.0 + dp[5]);
            let det = a00 * a11 - a01 * a10;
            if det.abs() < 1e-6 {
                return Err(Rejection::Diverged);
            }
            let inv = [a11 / det, -a01 / det, -a10 / det, a00 / det];
            let m_new = [
                m[0] * inv[0] + m[1] * inv[2],
                m[0] * inv[1] + m[1] * inv[3],
                m[2] * inv[0] + m[3] * inv[2],
                m[2] * inv[1] + m[3] * inv[3],
            ];
            let step = [
                m_new[0] * dp[0] + m_new[1] * dp[1],
                m_new[2] * dp[0] + m_new[3] * dp[1],
            ];
            // Squared distances: libm's hypot was 5 % of this stage's time.
            let dist2 = |c: [f64; 2]| (c[0] - pb[0] as f64).powi(2) + (c[1] - pb[1] as f64).powi(2);
            let dist2_before = dist2(c);
            c = [c[0] - step[0], c[1] - step[1]];
            m = m_new;
            // Gauss-Newton steps shrink near convergence, so an alignment twice the allowed shift
            // away, or beyond it and still moving away, does not come back; stopping it here saves
            // the rest of its iterations. (On long's 120 frames the second rule saves 30 % of the
            // iterations and stops 0.1 % of the alignments that would have converged in range.)
            let dist2 = dist2(c);
            let max_shift2 = (opts.max_shift as f64).powi(2);
            if dist2 > 4.0 * max_shift2 || (dist2 > max_shift2 && dist2 > dist2_before) {
                return Err(Rejection::Shift);
            }
            let det_m = m[0] * m[3] - m[1] * m[2];
            if !(0.1..=10.0).contains(&det_m) {
                return Err(Rejection::Diverged);
            }
            let affine_step = dp[2]
                .abs()
                .max(dp[3].abs())
                .max(dp[4].abs())
                .max(dp[5].abs());
            converged = step[0] * step[0] + step[1] * step[1] < 1e-4 && affine_step < 1e-3;
        }
        if !converged {
            return Err(Rejection::Diverged);
        }
        let position = [c[0] as f32, c[1] as f32];
        if (position[0] - pb[0]).hypot(position[1] - pb[1]) > opts.max_shift {
            return Err(Rejection::Shift);
        }
        // The aligned patch must lie in the valid region and be unsaturated, like the template.
        for (u, v) in [(-r, -r), (r, -r), (-r, r), (r, r), (0, 0)] {
            let (uf, vf) = (u as f64, v as f64);
            let x = c[0] + m[0] * uf + m[1] * vf;
            let y = c[1] + m[2] * uf + m[3] * vf;
            if !valid(mask, x as f32, y as f32) {
                return Err(Rejection::Masked);
            }
        }
        if warped.iter().any(|&w| w >= sat) {
            return Err(Rejection::Saturated);
        }
        let ncc = ncc(tmpl, &warped);
        if ncc < opts.min_ncc {
            return Err(Rejection::Ncc);
        }
        Ok(Alignment {
            position,
            affine: m.map(|v| v as f32),
            ncc,
        })
    }
}

/// Normalised cross-correlation of two equally long patches (0 for a flat one).
fn ncc(p: &[f32], q: &[f32]) -> f32 {
    let n = p.len() as f64;
    let mp = p.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mq = q.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut pq, mut pp, mut qq) = (0f64, 0f64, 0f64);
    for (&a, &b) in p.iter().zip(q) {
        let (da, db) = (a as f64 - mp, b as f64 - mq);
        pq += da * db;
        pp += da * da;
        qq += db * db;
    }
    if pp <= 0.0 || qq <= 0.0 {
        0.0
    } else {
        (pq / (pp * qq).sqrt()) as f32
    }
}

/// The affine d b / d a at each match, fitted (with a translation) to the matches within `radius`
/// pixels of it in a; the identity where fewer than six neighbours or a degenerate spread allow no
/// fit.
pub fn local_affines(pa: &[[f32; 2]], pb: &[[f32; 2]], radius: f32) -> Vec<[f32; 4]> {
    const IDENTITY: [f32; 4] = [1.0, 0.0, 0.0, 1.0];
    if pa.is_empty() {
        return Vec::new();
    }
    let cell = radius.max(1.0);
    let key = |p: [f32; 2]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, &p) in pa.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i);
    }
    let r2 = radius * radius;
    // Least-squares affine (with translation, relative to p) of the neighbours `nb`; None when
    // they are too few or too thinly spread.
    let fit = |p: [f32; 2], nb: &[usize]| -> Option<nalgebra::Matrix3x2<f64>> {
        if nb.len() < 6 {
            return None;
        }
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = nalgebra::Matrix3x2::<f64>::zeros();
        for &j in nb {
            let row =
                nalgebra::Vector3::new((pa[j][0] - p[0]) as f64, (pa[j][1] - p[1]) as f64, 1.0);
            ata += row * row.transpose();
            atb += row * nalgebra::RowVector2::new(pb[j][0] as f64, pb[j][1] as f64);
        }
        // A spread too thin in some direction (matches on a line) gives no affine.
        let spread = ata.fixed_view::<2, 2>(0, 0).into_owned() / nb.len() as f64;
        if spread.symmetric_eigenvalues().min() < (0.1 * radius as f64).powi(2) {
            return None;
        }
        Some(ata.cholesky()?.solve(&atb))
    };
    // Each match's fit is its own: in parallel (serial, it held the stage's driving thread
    // while the alignments waited).
    pa.par_iter()
        .map(|&p| {
            let (gx, gy) = key(p);
            let mut nb = Vec::new();
            for cx in gx - 1..=gx + 1 {
                for cy in gy - 1..=gy + 1 {
                    for &j in grid.get(&(cx, cy)).map_or(&[][..], |v| v.as_slice()) {
                        let (dx, dy) = (pa[j][0] - p[0], pa[j][1] - p[1]);
                        if dx * dx + dy * dy <= r2 {
                            nb.push(j);
                        }
                    }
                }
            }
            let Some(mut x) = fit(p, &nb) else {
                return IDENTITY;
            };
            // Wrong matches among the neighbours (verification only bounds their epipolar error)
            // pull a least-squares fit far off: drop the neighbours it does not explain and fit
            // again, twice.
            for _ in 0..2 {
                let res2: Vec<f64> = nb
                    .iter()
                    .map(|&j| {
                        let (dx, dy) = ((pa[j][0] - p[0]) as f64, (pa[j][1] - p[1]) as f64);
                        let bx = x[(0, 0)] * dx + x[(1, 0)] * dy + x[(2, 0)];
                        let by = x[(0, 1)] * dx + x[(1, 1)] * dy + x[(2, 1)];
                        // Squared: libm's hypot was 4 % of this stage.
                        (bx - pb[j][0] as f64).powi(2) + (by - pb[j][1] as f64).powi(2)
                    })
                    .collect();
                let mut sorted = res2.clone();
                let mid = sorted.len() / 2;
                let (_, median, _) = sorted.select_nth_unstable_by(mid, f64::total_cmp);
                let cut2 = (9.0 * *median).max(1.5 * 1.5);
                let kept: Vec<usize> = nb
                    .iter()
                    .zip(&res2)
                    .filter(|(_, &r2)| r2 <= cut2)
                    .map(|(&j, _)| j)
                    .collect();
                if kept.len() == nb.len() {
                    break;
                }
                nb = kept;
                match fit(p, &nb) {
                    Some(refit) => x = refit,
                    None => return IDENTITY,
                }
            }
            let a = [x[(0, 0)], x[(1, 0)], x[(0, 1)], x[(1, 1)]];
            let det = a[0] * a[3] - a[1] * a[2];
            if !(0.1..=10.0).contains(&det) {
                return IDENTITY;
            }
            a.map(|v| v as f32)
        })
        .collect()
}

/// One constraint between two keypoints (indices into the solve's unknowns):
/// `x[b] - A x[a] = r`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constraint {
    /// Unknown (keypoint displacement) in the earlier image.
    pub a: u32,
    /// Unknown (keypoint displacement) in the later image.
    pub b: u32,
    /// `A`, the alignment's local affine, row-major.
    pub affine: [f32; 4],
    /// `r`: where the alignment put a's point in b minus b's detected position (pixels).
    pub r: [f32; 2],
    /// The match it came from (running index over all aligned pairs' inliers).
    pub edge: u32,
}

#[inline]
fn apply(a: &[f32; 4], x: [f64; 2]) -> [f64; 2] {
    [
        a[0] as f64 * x[0] + a[1] as f64 * x[1],
        a[2] as f64 * x[0] + a[3] as f64 * x[1],
    ]
}

#[inline]
fn apply_t(a: &[f32; 4], x: [f64; 2]) -> [f64; 2] {
    [
        a[0] as f64 * x[0] + a[2] as f64 * x[1],
        a[1] as f64 * x[0] + a[3] as f64 * x[1],
    ]
}

/// Adds the constraint's Jacobian transposed times `e` to `out`: `e` at b, `-Aᵀ e` at a.
#[inline]
fn add_transposed(c: &Constraint, e: [f64; 2], out: &mut [[f64; 2]]) {
    let ob = &mut out[c.b as usize];
    ob[0] += e[0];
    ob[1] += e[1];
    let at = apply_t(&c.affine, e);
    let oa = &mut out[c.a as usize];
    oa[0] -= at[0];
    oa[1] -= at[1];
}

/// Residual of one constraint at `x`.
fn residual(c: &Constraint, x: &[[f64; 2]]) -> [f64; 2] {
    let ax = apply(&c.affine, x[c.a as usize]);
    let xb = x[c.b as usize];
    [xb[0] - ax[0] - c.r[0] as f64, xb[1] - ax[1] - c.r[1] as f64]
}

/// Least-squares displacements for `num` unknowns under `constraints` plus `lambda |x|²`, by
/// conjugate gradients with a 2x2 block-Jacobi preconditioner, from `x` (warm start). Returns the
/// iterations used.
pub fn solve_displacements(
    constraints: &[Constraint],
    lambda: f64,
    x: &mut [[f64; 2]],
    max_iterations: usize,
) -> usize {
    let num = x.len();
    // Preconditioner: the inverse diagonal blocks of the normal matrix.
    let mut diag = vec![[lambda, 0.0, 0.0, lambda]; num];
    let mut rhs = vec![[0f64; 2]; num];
    for c in constraints {
        let a = c.affine.map(|v| v as f64);
        let d = &mut diag[c.a as usize];
        d[0] += a[0] * a[0] + a[2] * a[2];
        d[1] += a[0] * a[1] + a[2] * a[3];
        d[2] += a[0] * a[1] + a[2] * a[3];
        d[3] += a[1] * a[1] + a[3] * a[3];
        let d = &mut diag[c.b as usize];
        d[0] += 1.0;
        d[3] += 1.0;
        add_transposed(c, [c.r[0] as f64, c.r[1] as f64], &mut rhs);
    }
    let inv: Vec<[f64; 4]> = diag
        .iter()
        .map(|d| {
            let det = d[0] * d[3] - d[1] * d[2];
            [d[3] / det, -d[1] / det, -d[2] / det, d[0] / det]
        })
        .collect();
    let normal = |v: &[[f64; 2]], out: &mut [[f64; 2]]| {
        for (o, vi) in out.iter_mut().zip(v) {
            *o = [lambda * vi[0], lambda * vi[1]];
        }
        for c in constraints {
            let ax = apply(&c.affine, v[c.a as usize]);
            let vb = v[c.b as usize];
            add_transposed(c, [vb[0] - ax[0], vb[1] - ax[1]], out);
        }
    };
    let precondition = |r: &[[f64; 2]], z: &mut [[f64; 2]]| {
        for ((zi, ri), m) in z.iter_mut().zip(r).zip(&inv) {
            *zi = [m[0] * ri[0] + m[1] * ri[1], m[2] * ri[0] + m[3] * ri[1]];
        }
    };
    let dot = |p: &[[f64; 2]], q: &[[f64; 2]]| -> f64 {
        p.iter()
            .zip(q)
            .map(|(a, b)| a[0] * b[0] + a[1] * b[1])
            .sum()
    };
    let mut ax = vec![[0f64; 2]; num];
    normal(x, &mut ax);
    let mut res: Vec<[f64; 2]> = rhs
        .iter()
        .zip(&ax)
        .map(|(b, a)| [b[0] - a[0], b[1] - a[1]])
        .collect();
    let rhs_norm = dot(&rhs, &rhs).sqrt();
    if rhs_norm == 0.0 {
        x.iter_mut().for_each(|v| *v = [0.0, 0.0]);
        return 0;
    }
    let mut z = vec![[0f64; 2]; num];
    precondition(&res, &mut z);
    let mut p = z.clone();
    let mut rz = dot(&res, &z);
    let mut ap = ax;
    for it in 0..max_iterations {
        if dot(&res, &res).sqrt() <= 1e-10 * rhs_norm {
            return it;
        }
        normal(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap <= 0.0 {
            return it;
        }
        let alpha = rz / pap;
        for ((xi, pi), (ri, api)) in x.iter_mut().zip(&p).zip(res.iter_mut().zip(&ap)) {
            xi[0] += alpha * pi[0];
            xi[1] += alpha * pi[1];
            ri[0] -= alpha * api[0];
            ri[1] -= alpha * api[1];
        }
        precondition(&res, &mut z);
        let rz_new = dot(&res, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for (pi, zi) in p.iter_mut().zip(&z) {
            pi[0] = zi[0] + beta * pi[0];
            pi[1] = zi[1] + beta * pi[1];
        }
    }
    max_iterations
}

/// A pair whose inliers were aligned: their edges are `first_edge..first_edge + len`.
struct AlignedPair {
    earlier: u32,
    later: u32,
    first_edge: u32,
    len: u32,
}

/// Which pairs keep all their inliers because the pairs with at least `min_confirmed` confirmed
/// matches do not connect their two images otherwise (a stretch of weak texture, fast motion or
/// frames dropped by selection): removing the unconfirmed inliers there would split the model.
/// Only the pairs marked in `graph` connect and are judged (the others get `false`): the graph a
/// consumer of the pairs sees.
fn bridging_pairs(
    pairs: &[AlignedPair],
    kept: &[usize],
    min_confirmed: usize,
    graph: &[bool],
) -> Vec<bool> {
    let mut index: HashMap<u32, usize> = HashMap::new();
    for p in pairs {
        let n = index.len();
        index.entry(p.earlier).or_insert(n);
        let n = index.len();
        index.entry(p.later).or_insert(n);
    }
    let mut parent: Vec<usize> = (0..index.len()).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for ((p, &n), _) in pairs.iter().zip(kept).zip(graph).filter(|(_, &g)| g) {
        if n >= min_confirmed {
            let (ra, rb) = (
                find(&mut parent, index[&p.earlier]),
                find(&mut parent, index[&p.later]),
            );
            parent[ra] = rb;
        }
    }
    // Every weak pair across a cut stays whole (not only one per cut: registering an image across
    // the gap needs several frames' points).
    let mut bridge = vec![false; pairs.len()];
    for (i, p) in pairs.iter().enumerate() {
        if graph[i] && kept[i] < min_confirmed {
            let (ra, rb) = (
                find(&mut parent, index[&p.earlier]),
                find(&mut parent, index[&p.later]),
            );
            bridge[i] = ra != rb;
        }
    }
    bridge
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random texture: a sum of Gaussian blobs, deterministic in `seed`.
    fn texture(w: u32, h: u32, seed: u64) -> impl Fn(f64, f64) -> f64 {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let blobs: Vec<(f64, f64, f64, f64)> = (0..(w * h / 40))
            .map(|_| {
                (
                    rng.random_range(-20.0..w as f64 + 20.0),
                    rng.random_range(-20.0..h as f64 + 20.0),
                    rng.random_range(1.5..4.0),
                    rng.random_range(-60.0..60.0),
                )
            })
            .collect();
        move |x, y| {
            let mut v = 120.0;
            for &(bx, by, s, a) in &blobs {
                let d2 = (x - bx).powi(2) + (y - by).powi(2);
                if d2 < 16.0 * s * s {
                    v += a * (-d2 / (2.0 * s * s)).exp();
                }
            }
            v.clamp(1.0, 240.0)
        }
    }

    /// Renders `f` at pixel centres, each pixel mapped through `to_tex` (image -> texture coords).
    fn render(
        w: u32,
        h: u32,
        f: &impl Fn(f64, f64) -> f64,
        to_tex: impl Fn(f64, f64) -> (f64, f64),
        gain: f64,
        offset: f64,
    ) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            // Average 3x3 sub-samples: a camera integrates over the pixel.
            let mut s = 0.0;
            for sy in 0..3 {
                for sx in 0..3 {
                    let (u, v) = to_tex(
                        x as f64 + (sx as f64 + 0.5) / 3.0,
                        y as f64 + (sy as f64 + 0.5) / 3.0,
                    );
                    s += f(u, v);
                }
            }
            image::Luma([(gain * s / 9.0 + offset).round().clamp(0.0, 255.0) as u8])
        })
    }

    #[test]
    fn alignment_recovers_a_zoomed_patch_despite_a_biased_start() {
        let (w, h) = (160, 160);
        let tex = texture(w, h, 7);
        let (cx, cy, zoom) = (80.0, 80.0, 1.25);
        // b is a zoomed about (cx, cy), brighter (the light comes closer): b(p) = a(c + (p - c) / zoom).
        let a = render(w, h, &tex, |x, y| (x, y), 1.0, 0.0);
        let b = render(
            w,
            h,
            &tex,
            |x, y| (cx + (x - cx) / zoom, cy + (y - cy) / zoom),
            1.1,
            5.0,
        );
        // The affine estimated from an identity start, and held at the true zoom (the default:
        // the mapper's pipeline starts from the neighbouring matches' affine).
        for (estimate_affine, start_affine) in [
            (true, [1.0, 0.0, 0.0, 1.0]),
            (false, [1.25, 0.0, 0.0, 1.25]),
        ] {
            let opts = RefineOptions {
                estimate_affine,
                ..Default::default()
            };
            let mut errors = Vec::new();
            for &(px, py) in &[
                (60.3f32, 70.7f32),
                (95.5, 62.25),
                (70.0, 101.4),
                (100.2, 98.9),
            ] {
                let truth = [
                    cx as f32 + (px - cx as f32) * zoom as f32,
                    cy as f32 + (py - cy as f32) * zoom as f32,
                ];
                // Start 0.6 px off (like the detector's bias under zoom).
                let start = [truth[0] - 0.4, truth[1] + 0.45];
                let al = align_patch(&a, &b, None, [px, py], start, start_affine, &opts)
                    .expect("a textured patch aligns");
                let err = (al.position[0] - truth[0]).hypot(al.position[1] - truth[1]);
                errors.push(err);
                assert!(
                    (al.affine[0] - 1.25).abs() < 0.05 && (al.affine[3] - 1.25).abs() < 0.05,
                    "affine {:?}",
                    al.affine
                );
                assert!(al.ncc > 0.98, "ncc {}", al.ncc);
            }
            let worst = errors.iter().cloned().fold(0f32, f32::max);
            assert!(
                worst < 0.05,
                "alignment errors {errors:?} px (estimate_affine {estimate_affine})"
            );
        }
    }

    #[test]
    fn alignment_refuses_flat_saturated_and_masked_patches() {
        let flat = GrayImage::from_pixel(64, 64, image::Luma([100]));
        let opts = RefineOptions::default();
        let id = [1.0, 0.0, 0.0, 1.0];
        assert!(align_patch(&flat, &flat, None, [32.0, 32.0], [32.0, 32.0], id, &opts).is_err());
        let tex = texture(64, 64, 3);
        let a = render(64, 64, &tex, |x, y| (x, y), 1.0, 0.0);
        assert!(align_patch(&a, &a, None, [32.0, 32.0], [32.3, 31.8], id, &opts).is_ok());
        let mut bright = a.clone();
        bright.put_pixel(33, 30, image::Luma([255]));
        assert!(align_patch(&bright, &a, None, [32.0, 32.0], [32.0, 32.0], id, &opts).is_err());
        let mut mask = GrayImage::from_pixel(64, 64, image::Luma([255]));
        mask.put_pixel(28, 28, image::Luma([0]));
        assert!(align_patch(&a, &a, Some(&mask), [32.0, 32.0], [32.0, 32.0], id, &opts).is_err());
        // Near the border the patch leaves the image.
        assert!(align_patch(&a, &a, None, [4.0, 32.0], [4.0, 32.0], id, &opts).is_err());
    }

    #[test]
    fn local_affine_fits_a_zoom_and_falls_back_to_identity() {
        let pa: Vec<[f32; 2]> = (0..100)
            .map(|i| [(i % 10) as f32 * 5.0 + 10.0, (i / 10) as f32 * 5.0 + 10.0])
            .collect();
        let pb: Vec<[f32; 2]> = pa
            .iter()
            .map(|p| {
                [
                    1.2 * p[0] - 0.1 * p[1] + 3.0,
                    0.05 * p[0] + 0.9 * p[1] - 2.0,
                ]
            })
            .collect();
        let a = local_affines(&pa, &pb, 12.0);
        for m in &a {
            for (got, want) in m.iter().zip([1.2, -0.1, 0.05, 0.9]) {
                assert!((got - want).abs() < 1e-4, "{m:?}");
            }
        }
        let lonely = local_affines(&pa[..3], &pb[..3], 12.0);
        assert!(lonely.iter().all(|m| *m == [1.0, 0.0, 0.0, 1.0]));
    }

    #[test]
    fn weak_pairs_stay_whole_only_across_gaps_of_the_strong_graph() {
        // Strong chains 1-2-3 and 4-5-6; weak pairs 3-4 and 2-4 cross the gap, 1-3 does not.
        let pair = |earlier, later, len| AlignedPair {
            earlier,
            later,
            first_edge: 0,
            len,
        };
        let pairs = [
            pair(1, 2, 500),
            pair(2, 3, 400),
            pair(4, 5, 450),
            pair(5, 6, 300),
            pair(3, 4, 200),
            pair(2, 4, 150),
            pair(1, 3, 300),
        ];
        let kept = [120, 90, 100, 60, 5, 2, 3];
        let bridge = bridging_pairs(&pairs, &kept, 30, &[true; 7]);
        assert_eq!(bridge, [false, false, false, false, true, true, false]);
        // Seen by a mapper without image 3 (a localised frame), the chain 1-2-4-5-6 has one cut,
        // 2-4, and the pairs with image 3 are not its to judge.
        let mapped = |p: &AlignedPair| p.earlier != 3 && p.later != 3;
        let graph: Vec<bool> = pairs.iter().map(mapped).collect();
        let bridge = bridging_pairs(&pairs, &kept, 30, &graph);
        assert_eq!(bridge, [false, false, false, false, false, true, false]);
    }

    #[test]
    fn solve_finds_consistent_displacements_of_a_track() {
        // A track over four images with zoom 1.1 between neighbours; the true displacements are
        // d = (0, 0.3, -0.2, 0.5) along x (and 0.1 * k along y). Constraints between all pairs are
        // generated from them; the solution must reproduce them up to the track's gauge (a common
        // motion through the affines), which the regulariser resolves towards small displacements.
        let zoom = |k: usize| 1.1f32.powi(k as i32);
        let d = [[0.0, 0.0], [0.3, 0.1], [-0.2, 0.2], [0.5, 0.3]];
        let mut cons = Vec::new();
        for i in 0..4 {
            for j in i + 1..4 {
                let s = zoom(j) / zoom(i);
                let affine = [s, 0.0, 0.0, s];
                let r = [d[j][0] - s * d[i][0], d[j][1] - s * d[i][1]];
                cons.push(Constraint {
                    a: i as u32,
                    b: j as u32,
                    affine,
                    r,
                    edge: cons.len() as u32,
                });
            }
        }
        let mut x = vec![[0f64; 2]; 4];
        solve_displacements(&cons, 1e-6, &mut x, 100);
        for c in &cons {
            let e = residual(c, &x);
            assert!(e[0].hypot(e[1]) < 1e-4, "residual {e:?}");
        }
        // The gauge: x_k = d_k + zoom(k) * g for one g.
        let g = [x[0][0] - d[0][0] as f64, x[0][1] - d[0][1] as f64];
        for k in 0..4 {
            let z = zoom(k) as f64;
            assert!((x[k][0] - d[k][0] as f64 - z * g[0]).abs() < 1e-4);
            assert!((x[k][1] - d[k][1] as f64 - z * g[1]).abs() < 1e-4);
        }
    }
}
