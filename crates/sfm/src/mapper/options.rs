//! [`MapperOptions`]: every threshold and schedule setting of the mapper.

use serde::Serialize;

/// Mapper settings. Defaults follow COLMAP 4.x where it has an equivalent, except the
/// initialisation, which accepts forward motion and smaller triangulation angles.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MapperOptions {
    /// Minimum verified matches for a pair to count.
    pub min_num_matches: usize,
    /// Minimum well-triangulated points of an initial pair.
    pub init_min_num_inliers: usize,
    /// Essential-matrix RANSAC threshold for the initial pair (pixels).
    pub init_max_error: f64,
    /// Minimum median triangulation angle of an initial pair (degrees). COLMAP's 16° rejects
    /// colonoscopy; forward motion along the lumen gives a few degrees.
    pub init_min_tri_angle: f64,
    /// Reject an initial pair when the homography explains this fraction of the essential
    /// inliers and its median angle is below twice `init_min_tri_angle` (rotation, plane).
    pub init_max_homography_ratio: f64,
    /// How many candidate pairs (most matches first) are scored for each initialisation.
    pub init_num_candidates: usize,
    /// Scoring stops after this many acceptable candidate pairs.
    pub init_num_valid: usize,
    /// How many initialisations may be tried for one segment before giving up.
    pub init_max_trials: usize,
    /// Absolute pose RANSAC threshold (pixels).
    pub abs_pose_max_error: f64,
    /// Minimum inliers for a registration.
    pub abs_pose_min_num_inliers: usize,
    /// Minimum inlier ratio for a registration.
    pub abs_pose_min_inlier_ratio: f64,
    /// Registration attempts per image and segment.
    pub max_reg_trials: usize,
    /// Reprojection error limit of new and continued observations (pixels).
    pub tri_max_error: f64,
    /// Minimum triangulation angle of a new point (degrees).
    pub tri_min_angle: f64,
    /// Observations with a larger reprojection error are removed (pixels).
    pub filter_max_reproj_error: f64,
    /// Points with a smaller largest triangulation angle are removed (degrees).
    pub filter_min_tri_angle: f64,
    /// Images refined in local BA (the new one plus the most connected).
    pub ba_local_num_images: usize,
    /// LM iterations of local BA (COLMAP: 25; global BA corrects what is left).
    pub ba_local_max_iterations: usize,
    /// Per point, at most this many observations from images outside the local set.
    pub ba_local_max_constant_views: usize,
    /// LM iterations of global BA.
    pub ba_global_max_iterations: usize,
    /// Relative cost decrease that ends the global BAs during growth. Later registrations and
    /// refinements correct what they leave; the last global BA of each segment uses the
    /// solver's tight default (1e-6).
    pub ba_global_function_tolerance: f64,
    /// Global BA when registered images grew by this ratio since the last one.
    pub ba_global_images_ratio: f64,
    /// Global BA when points grew by this ratio since the last one (COLMAP: 1.1; new points of
    /// forward motion grow fast, and the images ratio already keeps the model consistent).
    pub ba_global_points_ratio: f64,
    /// From this model size on, global BAs during growth hold what has settled constant (a
    /// frozen global BA) and run on the schedule below instead of the growth ratios
    /// alone; `usize::MAX` keeps every global BA full (the schedule before the freezing).
    pub ba_global_freeze_min_images: usize,
    /// The most recently registered images (and every point they observe) stay variable in a
    /// frozen global BA.
    pub ba_global_recent_images: usize,
    /// An older image or point is held constant when its last update in a BA moved its
    /// projections by less than this (pixels).
    pub ba_global_freeze_tolerance_px: f64,
    /// Frozen phase: a global BA at the latest after this many new images.
    pub ba_global_max_interval: usize,
    /// Frozen phase: a global BA when the local BAs since the last one moved their older images
    /// by this much in all (pixels, summed over local BAs of each one's largest image update).
    pub ba_global_max_local_motion_px: f64,
    /// A registration that observes this many points seen by no recent image closes a loop:
    /// the next global BA is full (nothing frozen).
    pub ba_global_loop_min_points: usize,
    /// Frozen phase: full global BAs (loops) at most when the model grew by this ratio since the
    /// last full one.
    pub ba_global_full_images_ratio: f64,
    /// Frozen phase: intrinsics of uncalibrated cameras are refined (in a full global BA) when the
    /// model grew by this ratio since their last refinement.
    pub ba_global_intrinsics_ratio: f64,
    /// LM iterations of a frozen global BA.
    pub ba_global_frozen_max_iterations: usize,
    /// Refine intrinsics in global BA: None = only cameras that are not calibrated.
    pub refine_intrinsics: Option<bool>,
    /// Segments with fewer registered images are dropped.
    pub min_model_size: usize,
    /// Stop after this many kept segments.
    pub max_num_models: usize,
    /// Merge two segments when at least this many 3D point pairs agree on a Sim3.
    pub merge_min_common_points: usize,
    /// Seed of every random choice.
    pub seed: u64,
}

impl Default for MapperOptions {
    fn default() -> Self {
        Self {
            min_num_matches: 15,
            init_min_num_inliers: 100,
            init_max_error: 4.0,
            init_min_tri_angle: 2.0,
            init_max_homography_ratio: 0.9,
            init_num_candidates: 30,
            init_num_valid: 6,
            init_max_trials: 20,
            abs_pose_max_error: 12.0,
            abs_pose_min_num_inliers: 30,
            abs_pose_min_inlier_ratio: 0.25,
            max_reg_trials: 2,
            tri_max_error: 4.0,
            tri_min_angle: 1.5,
            filter_max_reproj_error: 4.0,
            filter_min_tri_angle: 1.5,
            ba_local_num_images: 6,
            ba_local_max_iterations: 15,
            ba_local_max_constant_views: 4,
            ba_global_max_iterations: 50,
            ba_global_function_tolerance: 1e-4,
            ba_global_images_ratio: 1.1,
            ba_global_points_ratio: 1.3,
            ba_global_freeze_min_images: 40,
            ba_global_recent_images: 20,
            ba_global_freeze_tolerance_px: 0.1,
            ba_global_max_interval: 20,
            ba_global_max_local_motion_px: 20.0,
            ba_global_loop_min_points: 50,
            ba_global_full_images_ratio: 1.1,
            ba_global_intrinsics_ratio: 2.0,
            ba_global_frozen_max_iterations: 20,
            refine_intrinsics: None,
            min_model_size: 10,
            max_num_models: 50,
            merge_min_common_points: 30,
            seed: 0,
        }
    }
}
