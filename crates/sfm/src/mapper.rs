//! The incremental mapper: segments (sparse models) from verified correspondences.
//!
//! Per segment: choose an initial pair (inlier count, triangulation-angle distribution, essential
//! versus homography evidence; forward motion allowed, which colonoscopy needs), register further
//! images by P3P LO-RANSAC in the order of COLMAP's visibility-pyramid score, triangulate and
//! continue tracks, run local BA after every registration and global BA whenever the model grew by
//! a configurable ratio, filter by reprojection error and triangulation angle, retriangulate and
//! merge tracks. When nothing more registers (after one more global refinement, as COLMAP), the
//! segment is closed and a new one starts from the remaining images, relaxing the initial pair's
//! thresholds when none passes; small segments are dropped, segments that share enough 3D
//! structure are merged through a robust Sim3.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use endosfm_estimators::{
    relative_pose_from_essential, BearingPair, EssentialEstimator, HomographyEstimator, LoRansac,
    RansacOptions,
};
use endosfm_geometry::{Camera, Rigid3, Sim3};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::absolute_pose::{estimate_absolute_pose, AbsolutePoseOptions};
use crate::bundle_adjustment::{
    solve, BaImage, BaObservation, BaOptions, BaProblem, BaSelection, BlockState, Gauge,
    LossFunction, SolverOptions,
};
use crate::correspondence::Observation;
use crate::input::MapperInput;
use crate::triangulation::{triangulate_checked, triangulation_angle, TriangulationChecks};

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

/// A registered image of a segment.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentImage {
    /// cam_from_world.
    pub cam_from_world: Rigid3,
    /// Per keypoint: the 3D point it observes.
    pub point3d_ids: Vec<Option<u64>>,
}

/// A 3D point of a segment.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentPoint {
    /// World position.
    pub xyz: Vector3<f64>,
    /// Observations (image id, keypoint index).
    pub track: Vec<Observation>,
    /// Mean reprojection error over the track (pixels).
    pub error: f64,
}

/// One sparse model: registered images, 3D points and the (possibly refined) cameras.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Segment {
    /// Cameras by id (refined copies when intrinsics were estimated).
    pub cameras: BTreeMap<u32, Camera>,
    /// Registered images by id.
    pub images: BTreeMap<u32, SegmentImage>,
    /// Points by id.
    pub points: BTreeMap<u64, SegmentPoint>,
    next_point_id: u64,
}

impl Segment {
    /// Number of observations over all tracks.
    pub fn num_observations(&self) -> usize {
        self.points.values().map(|p| p.track.len()).sum()
    }

    /// Mean track length (0 without points).
    pub fn mean_track_length(&self) -> f64 {
        if self.points.is_empty() {
            0.0
        } else {
            self.num_observations() as f64 / self.points.len() as f64
        }
    }

    /// Mean reprojection error over all observations (pixels).
    pub fn mean_reprojection_error(&self) -> f64 {
        let n = self.num_observations();
        if n == 0 {
            return 0.0;
        }
        self.points
            .values()
            .map(|p| p.error * p.track.len() as f64)
            .sum::<f64>()
            / n as f64
    }
}

impl Segment {
    /// The segment as a COLMAP [`Reconstruction`](endosfm_colmap::Reconstruction): its cameras,
    /// registered images (all keypoints as 2D points) and 3D points (ids from 1, grey colour).
    pub fn to_reconstruction(
        &self,
        input: &MapperInput,
    ) -> Result<endosfm_colmap::Reconstruction, endosfm_colmap::Error> {
        use endosfm_colmap::{Image, Point2D, Point3D, Reconstruction, TrackElement};
        let mut rec = Reconstruction::new();
        let used: BTreeSet<u32> = self
            .images
            .keys()
            .filter_map(|id| input.images.get(id).map(|i| i.camera_id))
            .collect();
        for cam_id in used {
            let cam = self
                .cameras
                .get(&cam_id)
                .cloned()
                .unwrap_or_else(|| input.cameras[&cam_id].camera.clone());
            rec.add_camera(cam_id, cam);
        }
        for (&id, si) in &self.images {
            let im = &input.images[&id];
            let pts = im
                .keypoints
                .iter()
                .map(|k| Point2D::new(k.x as f64, k.y as f64))
                .collect();
            rec.add_image(Image::new(id, im.camera_id, im.name.clone(), pts))?;
            rec.register_image(id, si.cam_from_world)?;
        }
        for (&pid, p) in &self.points {
            rec.insert_point3d(
                pid + 1,
                Point3D {
                    xyz: p.xyz,
                    color: [128, 128, 128],
                    error: p.error,
                    track: p
                        .track
                        .iter()
                        .map(|&(image_id, point2d_idx)| TrackElement {
                            image_id,
                            point2d_idx,
                        })
                        .collect(),
                },
            )?;
        }
        Ok(rec)
    }
}

/// What happened to one segment, for summaries and reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentSummary {
    /// Index in the output (sparse/N).
    pub index: usize,
    /// Registered images.
    pub num_images: usize,
    /// First registered image by name (frame order).
    pub first_image: String,
    /// Last registered image by name (frame order).
    pub last_image: String,
    /// 3D points.
    pub num_points: usize,
    /// Observations.
    pub num_observations: usize,
    /// Mean track length.
    pub mean_track_length: f64,
    /// Mean reprojection error (pixels).
    pub mean_reprojection_error: f64,
    /// Initial pair (image ids).
    pub initial_pair: (u32, u32),
}

/// Wall time per stage (seconds) and counters of a whole run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MapperStats {
    /// Setting up the run (bearing vectors of every keypoint).
    pub time_load_s: f64,
    /// Choosing and reconstructing initial pairs.
    pub time_init_s: f64,
    /// Registering images (P3P LO-RANSAC and pose refinement).
    pub time_register_s: f64,
    /// Triangulating, continuing and retriangulating tracks.
    pub time_triangulate_s: f64,
    /// Local bundle adjustments.
    pub time_local_ba_s: f64,
    /// Global bundle adjustments.
    pub time_global_ba_s: f64,
    /// Filtering observations and points.
    pub time_filter_s: f64,
    /// Merging segments through a Sim3.
    pub time_merge_s: f64,
    /// The whole run.
    pub time_total_s: f64,
    /// Local bundle adjustments run.
    pub num_local_ba: usize,
    /// Global bundle adjustments run.
    pub num_global_ba: usize,
    /// Of those, global BAs with settled images and points held constant.
    pub num_global_ba_frozen: usize,
    /// Images held constant or left out, summed over the frozen global BAs.
    pub num_frozen_images: usize,
    /// Points held constant or left out, summed over the frozen global BAs.
    pub num_frozen_points: usize,
    /// LM iterations summed over all local BAs.
    pub num_local_ba_iterations: usize,
    /// LM iterations summed over all global BAs.
    pub num_global_ba_iterations: usize,
    /// Registration attempts that failed (an image may fail several times).
    pub num_registration_failures: usize,
    /// Segments dropped for having fewer than `min_model_size` images.
    pub num_dropped_segments: usize,
    /// Segments absorbed into another one through a Sim3 on shared structure.
    pub num_merged_segments: usize,
    /// Halvings of the initialisation thresholds (up to two per segment start).
    pub num_init_relaxations: usize,
}

/// Why a run produced nothing (not an error of the input: the run still ends cleanly).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum EmptyReason {
    /// Fewer than two images.
    TooFewImages,
    /// No pair with verified matches.
    NoVerifiedPairs,
    /// Pairs exist but none gave a usable initialisation (too few inliers, pure rotation, planar).
    NoInitialPair,
    /// Initialisations worked but every segment stayed below the minimum model size.
    AllSegmentsTooSmall,
    /// No connected set of images (over the verified pairs) is as large as the minimum model
    /// size, so no segment could be: found before mapping.
    TooFewConnected {
        /// Images in the largest connected set.
        largest: usize,
        /// Images in the input.
        images: usize,
        /// The minimum model size.
        min_model_size: usize,
    },
}

impl std::fmt::Display for EmptyReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EmptyReason::TooFewImages => f.write_str("fewer than two images in the database"),
            EmptyReason::NoVerifiedPairs => f.write_str(
                "the database has no verified image pairs (run 'endosfm match' first)",
            ),
            EmptyReason::NoInitialPair => f.write_str(
                "no image pair gives a usable initialisation (too few inliers, or every pair is degenerate: pure rotation or a plane)",
            ),
            EmptyReason::AllSegmentsTooSmall => {
                f.write_str("every segment stayed below the minimum model size")
            }
            EmptyReason::TooFewConnected {
                largest,
                images,
                min_model_size,
            } => write!(
                f,
                "the largest set of images connected by verified pairs has {largest} of the {images} images, fewer than the minimum model size {min_model_size} (--min-model-size)"
            ),
        }
    }
}

/// The result of a run.
#[derive(Debug, Clone, Default)]
pub struct MapperOutput {
    /// Kept segments, largest first.
    pub segments: Vec<Segment>,
    /// One per segment, same order.
    pub summaries: Vec<SegmentSummary>,
    /// Timings and counters.
    pub stats: MapperStats,
    /// Set when `segments` is empty.
    pub empty_reason: Option<EmptyReason>,
}

/// Progress callbacks (e.g. a progress bar); every method has a no-op default.
pub trait MapperProgress {
    /// Total number of images to consider.
    fn start(&self, _num_images: usize) {}
    /// An image was registered (total registered over all segments so far).
    fn registered(&self, _total: usize) {}
    /// A segment was closed.
    fn segment_done(&self, _num_images: usize, _kept: bool) {}
}

/// A progress sink that ignores everything.
pub struct NoProgress;
impl MapperProgress for NoProgress {}

/// The incremental mapper.
#[derive(Debug, Clone, Default)]
pub struct IncrementalMapper {
    /// Settings.
    pub options: MapperOptions,
}

impl IncrementalMapper {
    /// A mapper with the given options.
    pub fn new(options: MapperOptions) -> Self {
        Self { options }
    }

    /// Builds every segment the input supports. Never panics on degenerate input; an empty
    /// result carries its reason.
    pub fn run(&self, input: &MapperInput, progress: &dyn MapperProgress) -> MapperOutput {
        let t0 = Instant::now();
        let mut run = Run::new(input, &self.options);
        progress.start(input.images.len());
        let mut out = MapperOutput::default();
        if input.images.len() < 2 {
            out.empty_reason = Some(EmptyReason::TooFewImages);
            out.stats.time_total_s = t0.elapsed().as_secs_f64();
            return out;
        }
        if input.num_pairs() == 0 {
            out.empty_reason = Some(EmptyReason::NoVerifiedPairs);
            out.stats.time_total_s = t0.elapsed().as_secs_f64();
            return out;
        }
        let mut kept: Vec<(Segment, (u32, u32))> = Vec::new();
        let mut tried_pairs: BTreeSet<(u32, u32)> = BTreeSet::new();
        let mut any_init = false;
        let mut total_registered = 0usize;
        while kept.len() < self.options.max_num_models {
            let mut segment_result = None;
            for _ in 0..self.options.init_max_trials {
                let Some((pair, seg)) = run.initialize(&mut tried_pairs) else {
                    break;
                };
                any_init = true;
                let seg = run.grow(seg, progress, total_registered);
                if seg.images.len() >= self.options.min_model_size {
                    segment_result = Some((seg, pair));
                    break;
                }
                run.stats.num_dropped_segments += 1;
                progress.segment_done(seg.images.len(), false);
            }
            let Some((seg, pair)) = segment_result else {
                break;
            };
            for &id in seg.images.keys() {
                run.used.insert(id);
            }
            total_registered += seg.images.len();
            progress.segment_done(seg.images.len(), true);
            kept.push((seg, pair));
            if run.used.len() + 2 > input.images.len() {
                break;
            }
        }
        let tm = Instant::now();
        let kept = run.merge_segments(kept);
        run.stats.time_merge_s += tm.elapsed().as_secs_f64();
        let mut kept = kept;
        kept.sort_by(|a, b| b.0.images.len().cmp(&a.0.images.len()));
        for (i, (seg, pair)) in kept.into_iter().enumerate() {
            out.summaries.push(summarize(i, &seg, pair, input));
            out.segments.push(seg);
        }
        if out.segments.is_empty() {
            out.empty_reason = Some(if any_init {
                EmptyReason::AllSegmentsTooSmall
            } else {
                EmptyReason::NoInitialPair
            });
        }
        run.stats.time_total_s = t0.elapsed().as_secs_f64();
        out.stats = run.stats;
        out
    }
}

fn summarize(index: usize, seg: &Segment, pair: (u32, u32), input: &MapperInput) -> SegmentSummary {
    let mut names: Vec<&str> = seg
        .images
        .keys()
        .filter_map(|id| input.images.get(id).map(|i| i.name.as_str()))
        .collect();
    names.sort_unstable();
    SegmentSummary {
        index,
        num_images: seg.images.len(),
        first_image: names.first().map(|s| s.to_string()).unwrap_or_default(),
        last_image: names.last().map(|s| s.to_string()).unwrap_or_default(),
        num_points: seg.points.len(),
        num_observations: seg.num_observations(),
        mean_track_length: seg.mean_track_length(),
        mean_reprojection_error: seg.mean_reprojection_error(),
        initial_pair: pair,
    }
}

/// Whether some pair of camera centres sees `point` under at least `min_angle`.
fn any_angle_at_least(centers: &[Vector3<f64>], point: &Vector3<f64>, min_angle: f64) -> bool {
    for i in 0..centers.len() {
        for j in i + 1..centers.len() {
            if triangulation_angle(&centers[i], &centers[j], point) >= min_angle {
                return true;
            }
        }
    }
    false
}

/// Sets the flags of the images of `track` to `value`.
fn mark(flags: &mut [bool], track: &[Observation], value: bool) {
    for o in track {
        flags[o.0 as usize] = value;
    }
}

fn iso(r: &Rigid3) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(r.translation), r.rotation)
}

fn rigid(i: &Isometry3<f64>) -> Rigid3 {
    Rigid3::new(i.rotation, i.translation.vector)
}

/// State shared by the segments of one run.
struct Run<'a> {
    input: &'a MapperInput,
    opts: &'a MapperOptions,
    cameras: BTreeMap<u32, Camera>,
    /// Per image, per keypoint: unit bearing as f32 (NaN when the pixel has no ray): 12 bytes
    /// instead of 32 per keypoint, and f32 resolves 1e-7 rad, far below a pixel.
    bearings: BTreeMap<u32, Vec<[f32; 3]>>,
    /// Images in kept segments.
    used: BTreeSet<u32>,
    rng: ChaCha8Rng,
    stats: MapperStats,
    // Per-segment bookkeeping, reset by `initialize`.
    /// Per image: for each keypoint, how many of its correspondences observe a 3D point, and
    /// how many keypoints have at least one.
    visible: BTreeMap<u32, (Vec<u32>, usize)>,
    reg_trials: BTreeMap<u32, usize>,
    /// Image pairs already retriangulated in this segment.
    retriangulated: BTreeSet<(u32, u32)>,
    /// Global BAs use the solver's tight tolerance (each segment's last refinement, merges).
    final_ba: bool,
    /// The global BA schedule and freezing state of the segment being built.
    settle: Settle,
    /// How often the initialisation thresholds were halved because no model could start.
    init_relaxations: u32,
    /// Pairs that started a segment (kept or dropped): never candidates again, also after a
    /// relaxation makes the rejected pairs candidates again.
    started: BTreeSet<(u32, u32)>,
}

/// Pairs with a smaller fraction of triangulated correspondences are retriangulated (COLMAP's
/// `re_min_ratio`).
const RETRI_MIN_RATIO: f64 = 0.2;

/// The kind of a global BA during growth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GlobalBaKind {
    /// Every image and point variable; with `intrinsics`, the intrinsics of the cameras that are
    /// refined at all ([`MapperOptions::refine_intrinsics`]) too.
    Full { intrinsics: bool },
    /// Settled images and points held constant (or left out when nothing variable sees them),
    /// intrinsics constant: the problem stays about the size of the recent part of the model.
    Frozen,
}

/// Per-segment state of the global BA schedule and of the freezing: registration order, the
/// size of each image's and point's last update, and what happened since the last global BA.
#[derive(Debug, Clone, Default, PartialEq)]
struct Settle {
    /// Registration order of the segment's images.
    reg_index: BTreeMap<u32, usize>,
    num_registered: usize,
    /// How far (pixels of projection) the last BA that refined it moved each image / point;
    /// absent: not refined since it was added, or its track changed since.
    image_motion: BTreeMap<u32, f64>,
    point_motion: BTreeMap<u64, f64>,
    /// Sum over the local BAs since the last global BA of their largest older-image update.
    local_motion: f64,
    /// A registration saw many points that no recent image sees.
    loop_pending: bool,
    /// Model size at the last global BA, the last full one, the last one with intrinsics.
    last_images: usize,
    last_points: usize,
    last_full_images: usize,
    last_intrinsics_images: usize,
}

impl Settle {
    /// State for a segment that starts with `num_images` images and `num_points` points (the
    /// initial pair, refined once).
    fn new(images: &[u32], num_points: usize) -> Self {
        let mut s = Settle::default();
        for &id in images {
            s.register(id);
        }
        s.last_images = images.len();
        s.last_points = num_points;
        s.last_full_images = images.len();
        s.last_intrinsics_images = images.len();
        s
    }

    fn register(&mut self, image_id: u32) {
        self.reg_index.insert(image_id, self.num_registered);
        self.num_registered += 1;
    }

    /// Among the `ba_global_recent_images` most recently registered (or not registered here).
    fn is_recent(&self, image_id: u32, opts: &MapperOptions) -> bool {
        self.reg_index
            .get(&image_id)
            .is_none_or(|&k| k + opts.ba_global_recent_images >= self.num_registered)
    }

    fn image_settled(&self, image_id: u32, opts: &MapperOptions) -> bool {
        !self.is_recent(image_id, opts)
            && self
                .image_motion
                .get(&image_id)
                .is_some_and(|&m| m < opts.ba_global_freeze_tolerance_px)
    }

    fn point_settled(&self, point_id: u64, track: &[Observation], opts: &MapperOptions) -> bool {
        self.point_motion
            .get(&point_id)
            .is_some_and(|&m| m < opts.ba_global_freeze_tolerance_px)
            && track.iter().all(|o| !self.is_recent(o.0, opts))
    }

    /// The global BA due now, if any, for a model of `num_images` images and `num_points`
    /// points; `refines_intrinsics`: some camera of the model has its intrinsics refined.
    fn due(
        &self,
        opts: &MapperOptions,
        num_images: usize,
        num_points: usize,
        refines_intrinsics: bool,
    ) -> Option<GlobalBaKind> {
        let (ni, np) = (num_images as f64, num_points as f64);
        let grown = ni >= opts.ba_global_images_ratio * self.last_images as f64
            || np >= opts.ba_global_points_ratio * self.last_points as f64;
        if num_images < opts.ba_global_freeze_min_images {
            return grown.then_some(GlobalBaKind::Full { intrinsics: true });
        }
        let intrinsics = refines_intrinsics
            && ni >= opts.ba_global_intrinsics_ratio * self.last_intrinsics_images as f64;
        let full_loop = self.loop_pending
            && ni >= opts.ba_global_full_images_ratio * self.last_full_images as f64;
        if intrinsics || full_loop {
            return Some(GlobalBaKind::Full { intrinsics });
        }
        let frozen = grown
            || num_images >= self.last_images + opts.ba_global_max_interval
            || self.local_motion >= opts.ba_global_max_local_motion_px;
        frozen.then_some(GlobalBaKind::Frozen)
    }

    /// Records a global BA of `kind` at this model size.
    fn done(&mut self, kind: GlobalBaKind, num_images: usize, num_points: usize) {
        self.last_images = num_images;
        self.last_points = num_points;
        self.local_motion = 0.0;
        if let GlobalBaKind::Full { intrinsics } = kind {
            self.last_full_images = num_images;
            self.loop_pending = false;
            if intrinsics {
                self.last_intrinsics_images = num_images;
            }
        }
    }
}

/// How far (pixels at focal length `focal`) a pose update moves the projections of points at
/// distance `depth`: rotation angle plus centre shift over depth.
fn pose_motion_px(old: &Rigid3, new: &Rigid3, depth: f64, focal: f64) -> f64 {
    let angle = (new.rotation * old.rotation.inverse()).angle();
    let shift = (new.center() - old.center()).norm();
    focal * (angle + shift / depth.max(1e-12))
}

struct InitCandidate {
    score: f64,
    pair: (u32, u32),
    pose2: Isometry3<f64>,
    points: Vec<(Vector3<f64>, (u32, u32))>,
}

impl<'a> Run<'a> {
    fn new(input: &'a MapperInput, opts: &'a MapperOptions) -> Self {
        let cameras: BTreeMap<u32, Camera> = input
            .cameras
            .iter()
            .map(|(&id, c)| (id, c.camera.clone()))
            .collect();
        let mut run = Run {
            input,
            opts,
            cameras,
            bearings: BTreeMap::new(),
            used: BTreeSet::new(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            stats: MapperStats::default(),
            visible: BTreeMap::new(),
            reg_trials: BTreeMap::new(),
            retriangulated: BTreeSet::new(),
            final_ba: false,
            settle: Settle::default(),
            init_relaxations: 0,
            started: BTreeSet::new(),
        };
        let t = Instant::now();
        let ids: Vec<u32> = input.images.keys().copied().collect();
        for id in ids {
            run.update_bearings(id);
        }
        run.stats.time_load_s = t.elapsed().as_secs_f64();
        run
    }

    fn update_bearings(&mut self, image_id: u32) {
        let im = &self.input.images[&image_id];
        let cam = &self.cameras[&im.camera_id];
        let b = im
            .keypoints
            .iter()
            .map(|uv| match cam.unproject(&uv.cast::<f64>()) {
                Some(v) => [v.x as f32, v.y as f32, v.z as f32],
                None => [f32::NAN; 3],
            })
            .collect();
        self.bearings.insert(image_id, b);
    }

    fn focal(&self, image_id: u32) -> f64 {
        let cam_id = self.input.images[&image_id].camera_id;
        self.cameras[&cam_id].mean_focal_length().max(1e-9)
    }

    fn bearing(&self, obs: Observation) -> Option<Vector3<f64>> {
        let v = self.bearings.get(&obs.0)?.get(obs.1 as usize)?;
        if v[0].is_nan() {
            return None;
        }
        Some(Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64).normalize())
    }

    /// Pixel reprojection error of `xyz` at observation `obs` with pose `pose`.
    fn reproj_error(&self, pose: &Isometry3<f64>, obs: Observation, xyz: &Vector3<f64>) -> f64 {
        let im = &self.input.images[&obs.0];
        let cam = &self.cameras[&im.camera_id];
        let p = (pose * Point3::from(*xyz)).coords;
        match cam.project(&p) {
            Some(uv) => (uv - im.keypoints[obs.1 as usize].cast::<f64>()).norm(),
            None => f64::INFINITY,
        }
    }

    // ----- initialisation -------------------------------------------------------------------

    /// The initial pair's minimum well-triangulated points, after relaxations.
    fn init_min_num_inliers(&self) -> usize {
        self.opts.init_min_num_inliers >> self.init_relaxations
    }

    /// The initial pair's minimum median triangulation angle (degrees), after relaxations.
    fn init_min_tri_angle(&self) -> f64 {
        self.opts.init_min_tri_angle / f64::from(1u32 << self.init_relaxations)
    }

    /// Starts a segment. When no pair passes, the minimum inliers and angle are halved, at most
    /// twice, as COLMAP's incremental pipeline does for its first model: a slowly moving scope
    /// matched over a short sequential window gives only small angles, and a model from them
    /// beats no model. Unlike COLMAP this holds for every segment (each starts strict again): the
    /// stretch between two segments is often the fast, blurred one whose pairs only pass relaxed,
    /// and COLMAP's mapper still models it from its wide-baseline pairs.
    fn initialize(&mut self, tried: &mut BTreeSet<(u32, u32)>) -> Option<((u32, u32), Segment)> {
        let t = Instant::now();
        self.init_relaxations = 0;
        let mut result = self.initialize_inner(tried);
        while result.is_none() && self.init_relaxations < 2 {
            self.init_relaxations += 1;
            // Said once per run: later segments relax again, usually on their last few images.
            let message = format!(
                "no initial pair passes; relaxing the initialisation to {} points and a median angle of {}° (init_min_num_inliers, init_min_tri_angle halved, as COLMAP does)",
                self.init_min_num_inliers(),
                self.init_min_tri_angle()
            );
            if self.stats.num_init_relaxations == 0 {
                tracing::warn!("{message}");
            } else {
                tracing::debug!("{message}");
            }
            self.stats.num_init_relaxations += 1;
            // Pairs rejected under the stricter thresholds are candidates again.
            tried.clear();
            result = self.initialize_inner(tried);
        }
        self.stats.time_init_s += t.elapsed().as_secs_f64();
        result
    }

    fn initialize_inner(
        &mut self,
        tried: &mut BTreeSet<(u32, u32)>,
    ) -> Option<((u32, u32), Segment)> {
        // Candidates: the pairs of the best-connected free images (COLMAP also starts from the
        // images with the most correspondences). In a video the pairs of one image span several
        // frame gaps, so wide-baseline pairs compete with the adjacent ones on score.
        let min_matches = self.init_min_num_inliers().max(8);
        // Batches of candidates until one is acceptable: every rejected candidate joins
        // `tried`, so each batch is new, and the loop ends when the pairs run out (a first batch
        // of only degenerate pairs, e.g. near-pure rotation of a fisheye, must not end the run).
        let best = loop {
            let mut images: Vec<(usize, u32)> = self
                .input
                .graph
                .image_ids()
                .filter(|id| !self.used.contains(id))
                .map(|id| (self.input.graph.num_correspondences(id), id))
                .collect();
            images.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
            let mut candidates: Vec<(u32, u32)> = Vec::new();
            for &(_, id) in &images {
                if candidates.len() >= self.opts.init_num_candidates {
                    break;
                }
                let mut nb = self.input.graph.neighbors(id);
                nb.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
                for (other, n) in nb {
                    let pair = (id.min(other), id.max(other));
                    if n >= min_matches
                        && !self.used.contains(&other)
                        && !tried.contains(&pair)
                        && !self.started.contains(&pair)
                        && !candidates.contains(&pair)
                        && candidates.len() < self.opts.init_num_candidates
                    {
                        candidates.push(pair);
                    }
                }
            }
            let candidates_empty = candidates.is_empty();
            let mut best: Option<InitCandidate> = None;
            let mut num_valid = 0;
            for pair in candidates {
                // A handful of valid pairs is enough to choose from; evaluating is the expensive part.
                if num_valid >= self.opts.init_num_valid {
                    break;
                }
                match self.evaluate_init_pair(pair) {
                    Some(c) => {
                        num_valid += 1;
                        if best.as_ref().is_none_or(|b| c.score > b.score) {
                            best = Some(c);
                        }
                    }
                    None => {
                        tried.insert(pair);
                    }
                }
            }
            if best.is_some() || candidates_empty {
                break best;
            }
        };
        let best = best?;
        tried.insert(best.pair);
        self.started.insert(best.pair);
        // Build the segment.
        self.visible.clear();
        self.reg_trials.clear();
        self.retriangulated.clear();
        let mut seg = Segment {
            cameras: self.cameras.clone(),
            ..Default::default()
        };
        let (a, b) = best.pair;
        self.add_image(&mut seg, a, Isometry3::identity());
        self.add_image(&mut seg, b, best.pose2);
        self.settle = Settle::new(&[a, b], 0);
        for (x, (pa, pb)) in &best.points {
            // Matches that are not mutual (COLMAP databases allow them) can give a keypoint two
            // matches in the pair: it keeps its first point, one 3D point per keypoint.
            if seg.images[&a].point3d_ids[*pa as usize].is_some()
                || seg.images[&b].point3d_ids[*pb as usize].is_some()
            {
                continue;
            }
            self.create_point(&mut seg, *x, vec![(a, *pa), (b, *pb)]);
        }
        self.global_ba(&mut seg, GlobalBaKind::Full { intrinsics: true });
        self.filter_points(&mut seg, None);
        if seg.points.len() < self.init_min_num_inliers() / 2 {
            return self.initialize_inner(tried);
        }
        Some((best.pair, seg))
    }

    fn evaluate_init_pair(&mut self, pair: (u32, u32)) -> Option<InitCandidate> {
        let (a, b) = pair;
        let matches = self.input.graph.matches_between(a, b);
        let mut data = Vec::new();
        let mut idx = Vec::new();
        for &(pa, pb) in &matches {
            if let (Some(x1), Some(x2)) = (self.bearing((a, pa)), self.bearing((b, pb))) {
                data.push(BearingPair { x1, x2 });
                idx.push((pa, pb));
            }
        }
        if data.len() < self.init_min_num_inliers().max(8) {
            return None;
        }
        let f = 0.5 * (self.focal(a) + self.focal(b));
        let ransac_opts = RansacOptions {
            max_error: self.opts.init_max_error / f,
            seed: self.rng.random(),
            max_iterations: 2000,
            ..Default::default()
        };
        let e = LoRansac::new(EssentialEstimator, ransac_opts.clone())
            .run(&data)
            .ok()?;
        let inl: Vec<BearingPair> = data
            .iter()
            .zip(&e.inliers)
            .filter(|(_, &f)| f)
            .map(|(d, _)| *d)
            .collect();
        let (rel, _) = relative_pose_from_essential(&e.model, &inl)?;
        let pose2 = Isometry3::from_parts(Translation3::from(rel.translation), rel.rotation);
        let poses = [Isometry3::identity(), pose2];
        let checks = TriangulationChecks {
            min_angle: 0.0,
            max_angular_error: self.opts.init_max_error / f,
        };
        let c1 = Vector3::zeros();
        let c2 = pose2.inverse().translation.vector;
        let mut points = Vec::new();
        let mut angles = Vec::new();
        for (k, d) in data.iter().enumerate() {
            if !e.inliers[k] {
                continue;
            }
            if let Some(x) = triangulate_checked(&poses, &[d.x1, d.x2], &checks) {
                let ang = triangulation_angle(&c1, &c2, &x);
                angles.push(ang);
                if ang >= self.opts.tri_min_angle.to_radians() {
                    points.push((x, idx[k]));
                }
            }
        }
        angles.sort_by(f64::total_cmp);
        let median = angles.get(angles.len() / 2).copied().unwrap_or(0.0);
        tracing::debug!(
            "initial pair {pair:?}: {} matches, {} E inliers, {} points, median angle {:.2} deg",
            data.len(),
            e.num_inliers,
            points.len(),
            median.to_degrees()
        );
        if points.len() < self.init_min_num_inliers() {
            return None;
        }
        let min_angle = self.init_min_tri_angle().to_radians();
        if median < min_angle {
            return None;
        }
        // Homography evidence: a pair the homography explains as well is rotation or a plane.
        let h = LoRansac::new(HomographyEstimator, ransac_opts)
            .run(&data)
            .ok();
        let h_ratio = h.map_or(0.0, |h| h.num_inliers as f64 / e.num_inliers.max(1) as f64);
        if h_ratio > self.opts.init_max_homography_ratio && median < 2.0 * min_angle {
            return None;
        }
        // Many points, well triangulated: the score saturates the angle at 4x the minimum.
        let score = points.len() as f64 * (median / min_angle).min(4.0) * (1.0 - 0.5 * h_ratio);
        Some(InitCandidate {
            score,
            pair,
            pose2,
            points,
        })
    }

    // ----- state edits ------------------------------------------------------------------------

    fn add_image(&mut self, seg: &mut Segment, image_id: u32, pose: Isometry3<f64>) {
        let n = self.input.images[&image_id].keypoints.len();
        seg.images.insert(
            image_id,
            SegmentImage {
                cam_from_world: rigid(&pose),
                point3d_ids: vec![None; n],
            },
        );
    }

    fn bump_visible(&mut self, obs: Observation, delta: i64) {
        let input = self.input;
        // One map lookup per correspondence: this runs for every correspondence of every new
        // observation (a long track's observation has one per other frame of the track).
        for &(img, p) in input.graph.correspondences(obs.0, obs.1) {
            let (counts, nv) = self
                .visible
                .entry(img)
                .or_insert_with(|| (vec![0; input.images[&img].keypoints.len()], 0));
            let c = &mut counts[p as usize];
            let before = *c;
            *c = (*c as i64 + delta).max(0) as u32;
            if before == 0 && *c > 0 {
                *nv += 1;
            } else if before > 0 && *c == 0 {
                *nv = nv.saturating_sub(1);
            }
        }
    }

    fn create_point(
        &mut self,
        seg: &mut Segment,
        xyz: Vector3<f64>,
        track: Vec<Observation>,
    ) -> u64 {
        let id = seg.next_point_id;
        seg.next_point_id += 1;
        for &o in &track {
            let slot = &mut seg.images.get_mut(&o.0).expect("registered").point3d_ids[o.1 as usize];
            debug_assert!(slot.is_none(), "{o:?} already observes a point");
            *slot = Some(id);
            self.bump_visible(o, 1);
        }
        let mut p = SegmentPoint {
            xyz,
            track,
            error: 0.0,
        };
        p.error = self.point_error(seg, &p);
        seg.points.insert(id, p);
        id
    }

    fn point_error(&self, seg: &Segment, p: &SegmentPoint) -> f64 {
        if p.track.is_empty() {
            return 0.0;
        }
        p.track
            .iter()
            .map(|&o| self.reproj_error(&iso(&seg.images[&o.0].cam_from_world), o, &p.xyz))
            .sum::<f64>()
            / p.track.len() as f64
    }

    fn add_observation(&mut self, seg: &mut Segment, point_id: u64, obs: Observation) {
        let img = seg.images.get_mut(&obs.0).expect("registered");
        if img.point3d_ids[obs.1 as usize].is_some() {
            return;
        }
        img.point3d_ids[obs.1 as usize] = Some(point_id);
        seg.points
            .get_mut(&point_id)
            .expect("point")
            .track
            .push(obs);
        self.settle.point_motion.remove(&point_id);
        self.bump_visible(obs, 1);
    }

    fn delete_point(&mut self, seg: &mut Segment, point_id: u64) {
        self.settle.point_motion.remove(&point_id);
        if let Some(p) = seg.points.remove(&point_id) {
            for o in p.track {
                if let Some(img) = seg.images.get_mut(&o.0) {
                    img.point3d_ids[o.1 as usize] = None;
                }
                self.bump_visible(o, -1);
            }
        }
    }

    fn delete_observation(&mut self, seg: &mut Segment, point_id: u64, obs: Observation) {
        let Some(p) = seg.points.get_mut(&point_id) else {
            return;
        };
        if p.track.len() <= 2 {
            self.delete_point(seg, point_id);
            return;
        }
        p.track.retain(|&o| o != obs);
        seg.images.get_mut(&obs.0).expect("registered").point3d_ids[obs.1 as usize] = None;
        self.bump_visible(obs, -1);
    }

    // ----- growth -----------------------------------------------------------------------------

    fn grow(&mut self, mut seg: Segment, progress: &dyn MapperProgress, base: usize) -> Segment {
        self.settle.last_images = seg.images.len();
        self.settle.last_points = seg.points.len();
        let mut refined_since_failure = false;
        loop {
            let t = Instant::now();
            let registered = self.register_next(&mut seg);
            self.stats.time_register_s += t.elapsed().as_secs_f64();
            let Some(image_id) = registered else {
                // As COLMAP: before giving up, refine globally once (BA, retriangulation, track
                // completion), which can make enough points visible to the remaining images.
                if refined_since_failure {
                    break;
                }
                refined_since_failure = true;
                let kind = if seg.images.len() < self.opts.ba_global_freeze_min_images {
                    GlobalBaKind::Full { intrinsics: true }
                } else {
                    GlobalBaKind::Frozen
                };
                self.global_refinement(&mut seg, kind);
                continue;
            };
            refined_since_failure = false;
            progress.registered(base + seg.images.len());
            if seg.images.len() % 50 == 0 {
                // The cost curve of long videos: cumulative stage times against the model size.
                let s = &self.stats;
                tracing::info!(
                    "{} images registered, {} points, {} observations; so far: register {:.1} s, triangulate {:.1} s, local BA {:.1} s, global BA {:.1} s ({}), filter {:.1} s",
                    seg.images.len(),
                    seg.points.len(),
                    seg.num_observations(),
                    s.time_register_s,
                    s.time_triangulate_s,
                    s.time_local_ba_s,
                    s.time_global_ba_s,
                    s.num_global_ba,
                    s.time_filter_s
                );
            }
            let t = Instant::now();
            self.triangulate_image(&mut seg, image_id);
            self.stats.time_triangulate_s += t.elapsed().as_secs_f64();
            self.local_ba(&mut seg, image_id);
            let refines = seg.cameras.keys().any(|&c| self.refine_intrinsics_of(c));
            if let Some(kind) =
                self.settle
                    .due(self.opts, seg.images.len(), seg.points.len(), refines)
            {
                self.global_refinement(&mut seg, kind);
            }
        }
        // Always end with a tight, full refinement: the ones during growth stopped early or held
        // the settled part constant.
        self.final_ba = true;
        self.global_refinement(&mut seg, GlobalBaKind::Full { intrinsics: true });
        self.final_ba = false;
        seg
    }

    fn global_refinement(&mut self, seg: &mut Segment, kind: GlobalBaKind) {
        for _ in 0..2 {
            let scope = self.global_ba(seg, kind);
            let t = Instant::now();
            let removed = self.filter_points(seg, scope.as_ref().map(|s| &s.1));
            self.stats.time_filter_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let mut changed = self.retriangulate(seg, scope.as_ref().map(|s| &s.0));
            changed += self.complete_and_merge(seg, scope.as_ref().map(|s| &s.1));
            self.stats.time_triangulate_s += t.elapsed().as_secs_f64();
            // Another pass only when filtering and retriangulation changed more than 1 %.
            if removed + changed < seg.num_observations() / 100 + 1 {
                break;
            }
        }
        self.settle.done(kind, seg.images.len(), seg.points.len());
    }

    /// Registers the best next image of the pool; None when no candidate registers.
    fn register_next(&mut self, seg: &mut Segment) -> Option<u32> {
        let mut cands: Vec<(u64, u32)> = self
            .visible
            .iter()
            .filter(|(id, &(_, n))| {
                n >= self.opts.abs_pose_min_num_inliers
                    && !seg.images.contains_key(id)
                    && !self.used.contains(id)
                    && self.reg_trials.get(id).copied().unwrap_or(0) < self.opts.max_reg_trials
            })
            .map(|(&id, _)| (self.pyramid_score(id), id))
            .collect();
        cands.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        for (_, id) in cands {
            if self.try_register(seg, id) {
                return Some(id);
            }
            *self.reg_trials.entry(id).or_insert(0) += 1;
            self.stats.num_registration_failures += 1;
        }
        None
    }

    /// COLMAP's visibility pyramid: occupied cells of the visible points on 6 levels, finer
    /// levels weighted more, so that points spread over the image score higher.
    fn pyramid_score(&self, image_id: u32) -> u64 {
        let im = &self.input.images[&image_id];
        let cam = &self.cameras[&im.camera_id];
        let (w, h) = (cam.width.max(1) as f64, cam.height.max(1) as f64);
        let Some((vis, _)) = self.visible.get(&image_id) else {
            return 0;
        };
        const LEVELS: usize = 6;
        // Occupancy grids (n x n cells on level l, n = 2^(l+1)) and their occupied counts; this
        // runs for every candidate before every registration, so no sets.
        let mut grids: Vec<Vec<bool>> = (0..LEVELS)
            .map(|l| vec![false; (2usize << l) * (2usize << l)])
            .collect();
        let mut occupied = [0u64; LEVELS];
        for (p, &c) in vis.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let uv = im.keypoints[p].cast::<f64>();
            for (l, grid) in grids.iter_mut().enumerate() {
                let n = 2usize << l;
                let cx = ((uv.x / w * n as f64).floor().max(0.0) as usize).min(n - 1);
                let cy = ((uv.y / h * n as f64).floor().max(0.0) as usize).min(n - 1);
                let cell = &mut grid[cy * n + cx];
                if !*cell {
                    *cell = true;
                    occupied[l] += 1;
                }
            }
        }
        occupied
            .iter()
            .enumerate()
            .map(|(l, &k)| k * (2u64 << l))
            .sum()
    }

    fn try_register(&mut self, seg: &mut Segment, image_id: u32) -> bool {
        // 2D-3D correspondences: one per keypoint (its first correspondence with a 3D point).
        let n = self.input.images[&image_id].keypoints.len();
        let mut bearings = Vec::new();
        let mut points = Vec::new();
        let mut refs: Vec<(u32, u64)> = Vec::new();
        for p in 0..n as u32 {
            let Some(b) = self.bearing((image_id, p)) else {
                continue;
            };
            let mut seen = BTreeSet::new();
            for &(img, q) in self.input.graph.correspondences(image_id, p) {
                let Some(si) = seg.images.get(&img) else {
                    continue;
                };
                if let Some(pid) = si.point3d_ids[q as usize] {
                    if seen.insert(pid) {
                        bearings.push(b);
                        points.push(seg.points[&pid].xyz);
                        refs.push((p, pid));
                    }
                }
            }
        }
        if bearings.len() < self.opts.abs_pose_min_num_inliers {
            tracing::debug!(
                "image {image_id}: {} 2D-3D correspondences, too few to register",
                bearings.len()
            );
            return false;
        }
        let f = self.focal(image_id);
        let opts = AbsolutePoseOptions {
            max_angular_error: self.opts.abs_pose_max_error / f,
            ..Default::default()
        };
        let Some(res) = estimate_absolute_pose(&bearings, &points, &opts, &mut self.rng) else {
            tracing::debug!(
                "image {image_id}: no pose from {} 2D-3D correspondences",
                bearings.len()
            );
            return false;
        };
        if res.num_inliers < self.opts.abs_pose_min_num_inliers
            || (res.num_inliers as f64)
                < self.opts.abs_pose_min_inlier_ratio * bearings.len() as f64
        {
            tracing::debug!(
                "image {image_id}: {} of {} 2D-3D correspondences are pose inliers, too few to register",
                res.num_inliers,
                bearings.len()
            );
            return false;
        }
        // Loop closure: many inliers on points that no recent image sees.
        let old: BTreeSet<u64> = refs
            .iter()
            .zip(&res.inliers)
            .filter(|&(&(_, pid), &inl)| {
                inl && seg.points[&pid]
                    .track
                    .iter()
                    .all(|o| !self.settle.is_recent(o.0, self.opts))
            })
            .map(|(&(_, pid), _)| pid)
            .collect();
        if old.len() >= self.opts.ba_global_loop_min_points {
            tracing::debug!(
                "image {image_id}: {} inliers on points no recent image sees (loop)",
                old.len()
            );
            self.settle.loop_pending = true;
        }
        self.settle.register(image_id);
        self.add_image(seg, image_id, res.pose);
        // Inliers within the triangulation threshold join their tracks (one per keypoint).
        for (k, &(p, pid)) in refs.iter().enumerate() {
            if !res.inliers[k] || seg.images[&image_id].point3d_ids[p as usize].is_some() {
                continue;
            }
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            if pt.track.iter().any(|o| o.0 == image_id) {
                continue;
            }
            if self.reproj_error(&res.pose, (image_id, p), &pt.xyz) <= self.opts.tri_max_error {
                self.add_observation(seg, pid, (image_id, p));
            }
        }
        true
    }

    fn tri_checks(&self, image_id: u32) -> TriangulationChecks {
        TriangulationChecks {
            min_angle: self.opts.tri_min_angle.to_radians(),
            // Pixel errors are checked exactly afterwards; this only rejects gross failures.
            max_angular_error: 4.0 * self.opts.tri_max_error / self.focal(image_id),
        }
    }

    /// Continues tracks into `image_id` and triangulates its untriangulated correspondences.
    /// Returns the number of observations added.
    fn triangulate_image(&mut self, seg: &mut Segment, image_id: u32) -> usize {
        let n = self.input.images[&image_id].keypoints.len() as u32;
        self.triangulate_keypoints(seg, image_id, 0..n)
    }

    /// [`Self::triangulate_image`] for some keypoints of the image only.
    fn triangulate_keypoints(
        &mut self,
        seg: &mut Segment,
        image_id: u32,
        keypoints: impl IntoIterator<Item = u32>,
    ) -> usize {
        let mut added = 0;
        let pose = iso(&seg.images[&image_id].cam_from_world);
        let checks = self.tri_checks(image_id);
        for p in keypoints {
            if seg.images[&image_id].point3d_ids[p as usize].is_some() {
                continue;
            }
            if self.bearing((image_id, p)).is_none() {
                continue;
            }
            let corrs = self.input.graph.correspondences(image_id, p);
            if corrs.is_empty() {
                continue;
            }
            // Continuation: join an existing point that reprojects well.
            let mut joined = false;
            for &(img, q) in corrs {
                let Some(si) = seg.images.get(&img) else {
                    continue;
                };
                let Some(pid) = si.point3d_ids[q as usize] else {
                    continue;
                };
                let pt = &seg.points[&pid];
                if pt.track.iter().any(|o| o.0 == image_id) {
                    continue;
                }
                if self.reproj_error(&pose, (image_id, p), &pt.xyz) <= self.opts.tri_max_error {
                    self.add_observation(seg, pid, (image_id, p));
                    added += 1;
                    joined = true;
                    break;
                }
            }
            if joined {
                continue;
            }
            // New point from all untriangulated correspondences in registered images.
            let mut track = vec![(image_id, p)];
            for &(img, q) in corrs {
                if let Some(si) = seg.images.get(&img) {
                    if si.point3d_ids[q as usize].is_none()
                        && !track.iter().any(|o| o.0 == img)
                        && self.bearing((img, q)).is_some()
                    {
                        track.push((img, q));
                    }
                }
            }
            if track.len() < 2 {
                continue;
            }
            if let Some(x) = self.triangulate_track(seg, &track, &checks) {
                let good: Vec<Observation> = track
                    .iter()
                    .copied()
                    .filter(|&o| {
                        self.reproj_error(&iso(&seg.images[&o.0].cam_from_world), o, &x)
                            <= self.opts.tri_max_error
                    })
                    .collect();
                if good.len() >= 2 && good[0] == (image_id, p) {
                    added += good.len();
                    self.create_point(seg, x, good);
                }
            }
        }
        added
    }

    /// COLMAP's retriangulation after global BA: only pairs of registered images whose
    /// correspondences are mostly not triangulated (ratio below [`RETRI_MIN_RATIO`]), each pair
    /// once per segment. Retriangulating every keypoint of every image instead made each global
    /// refinement O(all keypoints x correspondences), mostly retrying the same failures.
    /// With `only`, just the pairs with at least one image of it.
    fn retriangulate(&mut self, seg: &mut Segment, only: Option<&BTreeSet<u32>>) -> usize {
        let pairs: Vec<(u32, u32)> = self
            .input
            .graph
            .pairs()
            .map(|(k, _)| k)
            .filter(|(a, b)| {
                seg.images.contains_key(a)
                    && seg.images.contains_key(b)
                    && only.is_none_or(|s| s.contains(a) || s.contains(b))
                    && !self.retriangulated.contains(&(*a, *b))
            })
            .collect();
        let input = self.input;
        let mut changed = 0;
        for (a, b) in pairs {
            let m = input.graph.pair_matches(a, b);
            let (ia, ib) = (&seg.images[&a].point3d_ids, &seg.images[&b].point3d_ids);
            let tri = m
                .iter()
                .filter(|&&(pa, pb)| {
                    matches!((ia[pa as usize], ib[pb as usize]), (Some(x), Some(y)) if x == y)
                })
                .count();
            if tri as f64 >= RETRI_MIN_RATIO * m.len() as f64 {
                continue;
            }
            self.retriangulated.insert((a, b));
            let ka: Vec<u32> = m
                .iter()
                .filter(|&&(pa, _)| ia[pa as usize].is_none())
                .map(|&(pa, _)| pa)
                .collect();
            let kb: Vec<u32> = m
                .iter()
                .filter(|&&(_, pb)| ib[pb as usize].is_none())
                .map(|&(_, pb)| pb)
                .collect();
            changed += self.triangulate_keypoints(seg, a, ka);
            changed += self.triangulate_keypoints(seg, b, kb);
        }
        changed
    }

    fn triangulate_track(
        &self,
        seg: &Segment,
        track: &[Observation],
        checks: &TriangulationChecks,
    ) -> Option<Vector3<f64>> {
        let poses: Vec<Isometry3<f64>> = track
            .iter()
            .map(|o| iso(&seg.images[&o.0].cam_from_world))
            .collect();
        let bearings: Vec<Vector3<f64>> = track.iter().map(|&o| self.bearing(o).unwrap()).collect();
        triangulate_checked(&poses, &bearings, checks)
    }

    /// Track completion (add untriangulated correspondences that reproject well) and merging of
    /// points linked by correspondences. Returns the number of changes.
    fn complete_and_merge(&mut self, seg: &mut Segment, only: Option<&BTreeSet<u64>>) -> usize {
        let ids: Vec<u64> = match only {
            Some(s) => s.iter().copied().collect(),
            None => seg.points.keys().copied().collect(),
        };
        let input = self.input;
        let mut changes = 0;
        let mut track = Vec::new();
        // Which images the point's track holds. A correspondence into one of them changes
        // nothing: it is the point's own observation, or a free keypoint of an image the point
        // is already seen in (one observation per image), or another point's, which cannot be
        // merged because the two share that image (`try_merge`'s first test). On long tracks
        // nearly every correspondence is such, and this flag answers without visiting the
        // image's keypoint slots (a cache miss each; the scan is quadratic in the track length).
        let num_ids = seg.images.keys().next_back().map_or(0, |&k| k as usize + 1);
        let mut in_track = vec![false; num_ids];
        for pid in ids {
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            // Seen in every registered image: no correspondence can add or merge anything.
            if pt.track.len() >= seg.images.len() {
                continue;
            }
            track.clear();
            track.extend_from_slice(&pt.track);
            mark(&mut in_track, &track, true);
            for &o in &track {
                for &(img, q) in input.graph.correspondences(o.0, o.1) {
                    if in_track.get(img as usize).copied().unwrap_or(false) {
                        continue;
                    }
                    let Some(si) = seg.images.get(&img) else {
                        continue;
                    };
                    // Most correspondences already observe this point: decide on the image's
                    // entry before looking the point up.
                    let slot = si.point3d_ids[q as usize];
                    if slot == Some(pid) {
                        continue;
                    }
                    let Some(pt) = seg.points.get(&pid) else {
                        break;
                    };
                    match slot {
                        None => {
                            if pt.track.iter().any(|t| t.0 == img)
                                || self.bearing((img, q)).is_none()
                            {
                                continue;
                            }
                            let pose = iso(&si.cam_from_world);
                            if self.reproj_error(&pose, (img, q), &pt.xyz)
                                <= self.opts.tri_max_error
                            {
                                self.add_observation(seg, pid, (img, q));
                                changes += 1;
                                in_track[img as usize] = true;
                            }
                        }
                        Some(other) if other != pid => {
                            if self.try_merge(seg, pid, other) {
                                changes += 1;
                                if let Some(p) = seg.points.get(&pid) {
                                    mark(&mut in_track, &p.track, true);
                                }
                            }
                        }
                        _ => {}
                    }
                }
            }
            mark(&mut in_track, &track, false);
            if let Some(p) = seg.points.get(&pid) {
                mark(&mut in_track, &p.track, false);
            }
        }
        changes
    }

    fn try_merge(&mut self, seg: &mut Segment, a: u64, b: u64) -> bool {
        let (Some(pa), Some(pb)) = (seg.points.get(&a), seg.points.get(&b)) else {
            return false;
        };
        if pb.track.iter().any(|o| pa.track.iter().any(|t| t.0 == o.0)) {
            return false;
        }
        let (na, nb) = (pa.track.len() as f64, pb.track.len() as f64);
        let x = (pa.xyz * na + pb.xyz * nb) / (na + nb);
        let ok = pa.track.iter().chain(&pb.track).all(|&o| {
            self.reproj_error(&iso(&seg.images[&o.0].cam_from_world), o, &x)
                <= self.opts.tri_max_error
        });
        if !ok {
            return false;
        }
        let pb = seg.points.remove(&b).expect("exists");
        for &o in &pb.track {
            seg.images.get_mut(&o.0).expect("registered").point3d_ids[o.1 as usize] = Some(a);
        }
        self.settle.point_motion.remove(&a);
        self.settle.point_motion.remove(&b);
        let pa = seg.points.get_mut(&a).expect("exists");
        pa.xyz = x;
        pa.track.extend(pb.track);
        let p = pa.clone();
        seg.points.get_mut(&a).expect("exists").error = self.point_error(seg, &p);
        true
    }

    /// Removes observations over the reprojection limit and points under the angle limit, for
    /// the given points or all. Returns the number of removed observations.
    fn filter_points(&mut self, seg: &mut Segment, only: Option<&BTreeSet<u64>>) -> usize {
        let ids: Vec<u64> = match only {
            Some(s) => s.iter().copied().collect(),
            None => seg.points.keys().copied().collect(),
        };
        let min_angle = self.opts.filter_min_tri_angle.to_radians();
        let max_error = self.opts.filter_max_reproj_error;
        let mut removed = 0;
        let mut bad = Vec::new();
        let mut centers = Vec::new();
        for pid in ids {
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            bad.clear();
            centers.clear();
            let mut sum = 0.0;
            for &o in &pt.track {
                let pose = &seg.images[&o.0].cam_from_world;
                let e = self.reproj_error(&iso(pose), o, &pt.xyz);
                if e > max_error {
                    bad.push(o);
                } else {
                    sum += e;
                    centers.push(pose.center());
                }
            }
            let good = pt.track.len() - bad.len();
            // Early exit on the first pair of rays that is wide enough (all pairs only for the
            // points that fail).
            let wide = good >= 2 && any_angle_at_least(&centers, &pt.xyz, min_angle);
            if good < 2 || !wide {
                removed += pt.track.len();
                self.delete_point(seg, pid);
                continue;
            }
            for &o in &bad {
                removed += 1;
                self.delete_observation(seg, pid, o);
            }
            if let Some(p) = seg.points.get_mut(&pid) {
                p.error = sum / good as f64;
            }
        }
        removed
    }

    // ----- bundle adjustment ------------------------------------------------------------------

    fn refine_intrinsics_of(&self, camera_id: u32) -> bool {
        match self.opts.refine_intrinsics {
            Some(v) => v,
            None => !self.input.cameras[&camera_id].calibrated,
        }
    }

    /// Builds a BA problem over `variable` images plus the other images that see its points
    /// (constant), and writes the result back. `points`: the points of the problem and whether
    /// each is refined (None: every point of the variable images, refined); constant points
    /// contribute only their observations in variable images. `intrinsics`: refine the cameras
    /// that are refined at all (never in local BA). Records each refined image's and point's
    /// update in `settle`; returns the largest update (pixels) of a refined image other than
    /// `variable[0]`.
    fn run_ba(
        &mut self,
        seg: &mut Segment,
        variable: &[u32],
        points: Option<&BTreeMap<u64, bool>>,
        local: bool,
        intrinsics: bool,
    ) -> f64 {
        let var_set: BTreeSet<u32> = variable.iter().copied().collect();
        let mut point_ids: BTreeMap<u64, bool> = BTreeMap::new();
        match points {
            Some(p) => point_ids.clone_from(p),
            None => {
                for id in variable {
                    for pid in seg.images[id].point3d_ids.iter().flatten() {
                        point_ids.insert(*pid, true);
                    }
                }
            }
        }
        // One rule for which observations take part: local BA gives long tracks a few constant
        // views, enough to hold the point (the rest only slows the solve); a constant point
        // counts only where a variable image sees it; global BA uses every other observation.
        let keep = |constant_obs: &mut usize, image: u32, variable_point: bool| -> bool {
            if var_set.contains(&image) {
                return true;
            }
            if local {
                if *constant_obs >= self.opts.ba_local_max_constant_views {
                    return false;
                }
                *constant_obs += 1;
                return true;
            }
            variable_point
        };
        let mut image_ids: BTreeSet<u32> = var_set.clone();
        // Observations the problem will hold (same selection as below), so that its list is
        // allocated once at its final size: the global BA's largest allocation.
        let mut num_obs = 0usize;
        for (pid, &var) in &point_ids {
            let mut constant_obs = 0;
            for o in &seg.points[pid].track {
                if keep(&mut constant_obs, o.0, var) {
                    image_ids.insert(o.0);
                    num_obs += 1;
                }
            }
        }
        let image_list: Vec<u32> = image_ids.iter().copied().collect();
        let image_index: BTreeMap<u32, usize> = image_list
            .iter()
            .enumerate()
            .map(|(i, &id)| (id, i))
            .collect();
        let camera_list: Vec<u32> = image_list
            .iter()
            .map(|id| self.input.images[id].camera_id)
            .collect::<BTreeSet<u32>>()
            .into_iter()
            .collect();
        let camera_index: BTreeMap<u32, usize> = camera_list
            .iter()
            .enumerate()
            .map(|(i, &id)| (id, i))
            .collect();
        let point_list: Vec<(u64, bool)> = point_ids.iter().map(|(&k, &v)| (k, v)).collect();
        let mut problem = BaProblem {
            cameras: camera_list
                .iter()
                .map(|id| self.cameras[id].clone())
                .collect(),
            images: image_list
                .iter()
                .map(|id| BaImage {
                    camera: camera_index[&self.input.images[id].camera_id],
                    cam_from_world: seg.images[id].cam_from_world,
                })
                .collect(),
            points: point_list
                .iter()
                .map(|(pid, _)| seg.points[pid].xyz)
                .collect(),
            observations: Vec::with_capacity(num_obs),
        };
        for (k, (pid, var)) in point_list.iter().enumerate() {
            let mut constant_obs = 0;
            for &o in &seg.points[pid].track {
                if keep(&mut constant_obs, o.0, *var) {
                    problem.observations.push(BaObservation {
                        image: image_index[&o.0],
                        point: k,
                        uv: self.input.images[&o.0].keypoints[o.1 as usize].cast::<f64>(),
                    });
                }
            }
        }
        let refine_cams: Vec<bool> = camera_list
            .iter()
            .map(|&id| {
                !local && intrinsics && self.refine_intrinsics_of(id) && seg.images.len() >= 3
            })
            .collect();
        let selection = BaSelection {
            images: image_list
                .iter()
                .map(|id| {
                    if var_set.contains(id) {
                        BlockState::Variable
                    } else {
                        BlockState::Constant
                    }
                })
                .collect(),
            points: point_list
                .iter()
                .map(|&(_, var)| {
                    if var {
                        BlockState::Variable
                    } else {
                        BlockState::Constant
                    }
                })
                .collect(),
            constant_cameras: refine_cams.iter().map(|r| !r).collect(),
        };
        let frozen = points.is_some() && !local;
        let options = BaOptions {
            refine_focal_length: true,
            refine_principal_point: false,
            refine_extra_params: true,
            refine_poses: true,
            refine_points: true,
            loss: LossFunction::SoftL1 { scale: 1.0 },
            gauge: Gauge::TwoImages,
            solver: SolverOptions {
                max_num_iterations: if local {
                    self.opts.ba_local_max_iterations
                } else if frozen {
                    self.opts.ba_global_frozen_max_iterations
                } else {
                    self.opts.ba_global_max_iterations
                },
                function_tolerance: if local || self.final_ba {
                    SolverOptions::default().function_tolerance
                } else {
                    self.opts.ba_global_function_tolerance
                },
                ..Default::default()
            },
        };
        match solve(&mut problem, &selection, &options) {
            Ok(summary) => {
                if local {
                    self.stats.num_local_ba_iterations += summary.iterations;
                } else {
                    self.stats.num_global_ba_iterations += summary.iterations;
                }
                tracing::debug!(
                    "{} BA: {} images ({} variable), {} points, {} observations, {} iterations, {:.3} s ({:?})",
                    if local { "local" } else if frozen { "frozen global" } else { "global" },
                    problem.images.len(),
                    var_set.len(),
                    problem.points.len(),
                    problem.observations.len(),
                    summary.iterations,
                    summary.total_time_s,
                    summary.termination
                )
            }
            Err(e) => {
                tracing::warn!("bundle adjustment failed: {e}");
                return 0.0;
            }
        }
        // How far each refined block moved, in pixels: what the freezing decides on. Measured
        // before the write-back (old poses, old points); changes nothing in the result.
        let mut older_motion = 0.0f64;
        for (i, id) in image_list.iter().enumerate() {
            if !var_set.contains(id) {
                continue;
            }
            let old = &seg.images[id].cam_from_world;
            let (mut sum, mut n) = (0.0, 0usize);
            for pid in seg.images[id].point3d_ids.iter().flatten() {
                let z = old.transform_point(&seg.points[pid].xyz).z;
                if z > 0.0 {
                    sum += z;
                    n += 1;
                }
            }
            let m = if n == 0 {
                f64::INFINITY
            } else {
                pose_motion_px(
                    old,
                    &problem.images[i].cam_from_world,
                    sum / n as f64,
                    self.focal(*id),
                )
            };
            self.settle.image_motion.insert(*id, m);
            if *id != variable[0] {
                older_motion = older_motion.max(m);
            }
        }
        for (k, &(pid, var)) in point_list.iter().enumerate() {
            if !var {
                continue;
            }
            let p = &seg.points[&pid];
            let first = p.track[0];
            let depth = (p.xyz - seg.images[&first.0].cam_from_world.center()).norm();
            let m = self.focal(first.0) * (problem.points[k] - p.xyz).norm() / depth.max(1e-12);
            self.settle.point_motion.insert(pid, m);
        }
        for (i, id) in image_list.iter().enumerate() {
            if var_set.contains(id) {
                seg.images.get_mut(id).expect("registered").cam_from_world =
                    problem.images[i].cam_from_world;
            }
        }
        for (k, &(pid, var)) in point_list.iter().enumerate() {
            if var {
                seg.points.get_mut(&pid).expect("exists").xyz = problem.points[k];
            }
        }
        let mut changed_cams = Vec::new();
        for (i, id) in camera_list.iter().enumerate() {
            if refine_cams[i] && self.cameras[id] != problem.cameras[i] {
                self.cameras.insert(*id, problem.cameras[i].clone());
                seg.cameras.insert(*id, problem.cameras[i].clone());
                changed_cams.push(*id);
            }
        }
        if !changed_cams.is_empty() {
            let ids: Vec<u32> = self
                .input
                .images
                .iter()
                .filter(|(_, im)| changed_cams.contains(&im.camera_id))
                .map(|(&id, _)| id)
                .collect();
            for id in ids {
                self.update_bearings(id);
            }
        }
        older_motion
    }

    /// A global BA of `kind`. Frozen: returns the refined images and points (what the rest of
    /// the refinement then revisits); full: None.
    fn global_ba(
        &mut self,
        seg: &mut Segment,
        kind: GlobalBaKind,
    ) -> Option<(BTreeSet<u32>, BTreeSet<u64>)> {
        let t = Instant::now();
        let scope = match kind {
            GlobalBaKind::Full { intrinsics } => {
                let ids: Vec<u32> = seg.images.keys().copied().collect();
                self.run_ba(seg, &ids, None, false, intrinsics);
                None
            }
            GlobalBaKind::Frozen => {
                let (images, points) = self.frozen_plan(seg);
                let ids: Vec<u32> = images.iter().copied().collect();
                self.stats.num_global_ba_frozen += 1;
                self.stats.num_frozen_images += seg.images.len() - images.len();
                let variable: BTreeSet<u64> =
                    points.iter().filter(|p| *p.1).map(|p| *p.0).collect();
                self.stats.num_frozen_points += seg.points.len() - variable.len();
                self.run_ba(seg, &ids, Some(&points), false, false);
                Some((images, variable))
            }
        };
        self.stats.num_global_ba += 1;
        self.stats.time_global_ba_s += t.elapsed().as_secs_f64();
        scope
    }

    /// The problem of a frozen global BA: the images that have not settled (refined), and the
    /// points that have not (refined) plus the settled points those images see (constant).
    fn frozen_plan(&self, seg: &Segment) -> (BTreeSet<u32>, BTreeMap<u64, bool>) {
        let images: BTreeSet<u32> = seg
            .images
            .keys()
            .copied()
            .filter(|&id| !self.settle.image_settled(id, self.opts))
            .collect();
        let mut points: BTreeMap<u64, bool> = BTreeMap::new();
        for (&pid, p) in &seg.points {
            if !self.settle.point_settled(pid, &p.track, self.opts) {
                points.insert(pid, true);
            }
        }
        for id in &images {
            for pid in seg.images[id].point3d_ids.iter().flatten() {
                points.entry(*pid).or_insert(false);
            }
        }
        (images, points)
    }

    fn local_ba(&mut self, seg: &mut Segment, image_id: u32) {
        let t = Instant::now();
        // The new image and the images sharing the most points with it.
        let mut shared: BTreeMap<u32, usize> = BTreeMap::new();
        for pid in seg.images[&image_id].point3d_ids.iter().flatten() {
            for o in &seg.points[pid].track {
                if o.0 != image_id {
                    *shared.entry(o.0).or_insert(0) += 1;
                }
            }
        }
        let mut order: Vec<(usize, u32)> = shared.into_iter().map(|(id, n)| (n, id)).collect();
        order.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut variable = vec![image_id];
        variable.extend(
            order
                .iter()
                .take(self.opts.ba_local_num_images.saturating_sub(1))
                .map(|x| x.1),
        );
        let moved = self.run_ba(seg, &variable, None, true, false);
        if moved.is_finite() {
            self.settle.local_motion += moved;
        }
        self.stats.num_local_ba += 1;
        self.stats.time_local_ba_s += t.elapsed().as_secs_f64();
        // Complete and merge the tracks that the registration touched (the new image's points:
        // the other refined images' points were completed when they were registered, and global
        // refinements complete everything), then filter all refined points. Completing every
        // refined image's points made this step several times the local BA itself.
        let t = Instant::now();
        let touched: BTreeSet<u64> = seg.images[&image_id]
            .point3d_ids
            .iter()
            .flatten()
            .copied()
            .collect();
        self.complete_and_merge(seg, Some(&touched));
        let mut pids: BTreeSet<u64> = BTreeSet::new();
        for id in &variable {
            pids.extend(seg.images[id].point3d_ids.iter().flatten().copied());
        }
        self.filter_points(seg, Some(&pids));
        self.stats.time_filter_s += t.elapsed().as_secs_f64();
    }

    // ----- segment merging --------------------------------------------------------------------

    /// Merges segments linked by correspondences between their 3D points, via a RANSAC Sim3 on
    /// the linked point pairs. Greedy: larger segments absorb smaller ones.
    fn merge_segments(
        &mut self,
        mut segs: Vec<(Segment, (u32, u32))>,
    ) -> Vec<(Segment, (u32, u32))> {
        if segs.len() < 2 {
            return segs;
        }
        segs.sort_by(|a, b| b.0.images.len().cmp(&a.0.images.len()));
        let mut i = 0;
        while i < segs.len() {
            let mut j = i + 1;
            while j < segs.len() {
                if let Some(sim) = self.segment_sim3(&segs[i].0, &segs[j].0) {
                    let (b, _) = segs.remove(j);
                    let mut a = std::mem::take(&mut segs[i].0);
                    self.absorb(&mut a, b, &sim);
                    segs[i].0 = a;
                    self.stats.num_merged_segments += 1;
                    continue;
                }
                j += 1;
            }
            i += 1;
        }
        segs
    }

    /// Sim3 mapping `b`'s world into `a`'s, from points linked by correspondences.
    fn segment_sim3(&mut self, a: &Segment, b: &Segment) -> Option<Sim3> {
        let mut src = Vec::new();
        let mut dst = Vec::new();
        let mut seen = BTreeSet::new();
        for (&img, si) in &b.images {
            for (p, pid) in si.point3d_ids.iter().enumerate() {
                let Some(pid) = pid else { continue };
                for &(img2, q) in self.input.graph.correspondences(img, p as u32) {
                    if let Some(sa) = a.images.get(&img2) {
                        if let Some(pa) = sa.point3d_ids[q as usize] {
                            if seen.insert((pa, *pid)) {
                                src.push(b.points[pid].xyz);
                                dst.push(a.points[&pa].xyz);
                            }
                        }
                    }
                }
            }
        }
        if src.len() < self.opts.merge_min_common_points {
            return None;
        }
        // RANSAC over 3-point Umeyama; inliers within 5 % of the scene extent of `a`.
        let centroid = dst.iter().sum::<Vector3<f64>>() / dst.len() as f64;
        let extent = (dst
            .iter()
            .map(|d| (d - centroid).norm_squared())
            .sum::<f64>()
            / dst.len() as f64)
            .sqrt();
        let thr = 0.05 * extent.max(1e-9);
        let mut best: Option<(usize, Sim3)> = None;
        for _ in 0..200 {
            let idx: Vec<usize> = (0..3)
                .map(|_| self.rng.random_range(0..src.len()))
                .collect();
            if idx[0] == idx[1] || idx[1] == idx[2] || idx[0] == idx[2] {
                continue;
            }
            let s: Vec<_> = idx.iter().map(|&k| src[k]).collect();
            let d: Vec<_> = idx.iter().map(|&k| dst[k]).collect();
            let Some(sim) = Sim3::umeyama(&s, &d, true) else {
                continue;
            };
            let n = src
                .iter()
                .zip(&dst)
                .filter(|(s, d)| (sim.transform_point(s) - **d).norm() < thr)
                .count();
            if best.as_ref().is_none_or(|b| n > b.0) {
                best = Some((n, sim));
            }
        }
        let (n, sim) = best?;
        if n < self.opts.merge_min_common_points || (n as f64) < 0.5 * src.len() as f64 {
            return None;
        }
        let (s, d): (Vec<_>, Vec<_>) = src
            .iter()
            .zip(&dst)
            .filter(|(s, d)| (sim.transform_point(s) - **d).norm() < thr)
            .map(|(s, d)| (*s, *d))
            .unzip();
        Sim3::umeyama(&s, &d, true)
    }

    fn absorb(&mut self, a: &mut Segment, b: Segment, sim: &Sim3) {
        let mut pid_map = BTreeMap::new();
        for (&img, si) in &b.images {
            self.add_image(a, img, iso(&sim.transform_pose(&si.cam_from_world)));
        }
        for (pid, pt) in b.points {
            let new_id = a.next_point_id;
            a.next_point_id += 1;
            for &o in &pt.track {
                a.images.get_mut(&o.0).expect("added").point3d_ids[o.1 as usize] = Some(new_id);
            }
            a.points.insert(
                new_id,
                SegmentPoint {
                    xyz: sim.transform_point(&pt.xyz),
                    track: pt.track,
                    error: pt.error,
                },
            );
            pid_map.insert(pid, new_id);
        }
        // Join tracks across the seam, refine, clean.
        self.visible.clear();
        self.complete_and_merge(a, None);
        self.final_ba = true;
        self.global_ba(a, GlobalBaKind::Full { intrinsics: true });
        self.final_ba = false;
        self.filter_points(a, None);
    }
}

/// Rotation (radians) and position error helpers for evaluating segments against ground truth.
pub mod eval {
    use super::*;

    /// Compares `segment` with ground-truth poses (by image id): (median rotation error in
    /// degrees after the best world rotation, RMS camera-centre error after a Umeyama Sim3 (ATE),
    /// ground-truth path length), or None with fewer than three common images.
    pub fn align_to_ground_truth(
        segment: &Segment,
        truth: &BTreeMap<u32, Rigid3>,
    ) -> Option<(f64, f64, f64)> {
        let ids: Vec<u32> = segment
            .images
            .keys()
            .copied()
            .filter(|id| truth.contains_key(id))
            .collect();
        if ids.len() < 3 {
            return None;
        }
        let src: Vec<Vector3<f64>> = ids
            .iter()
            .map(|id| segment.images[id].cam_from_world.center())
            .collect();
        let dst: Vec<Vector3<f64>> = ids.iter().map(|id| truth[id].center()).collect();
        let sim = Sim3::umeyama(&src, &dst, true)?;
        // Rotations are aligned on their own (chordal mean of G_i^-1 R_i): camera centres of a
        // nearly straight path leave the roll about the path axis undetermined.
        let q0 =
            truth[&ids[0]].rotation.inverse() * segment.images[&ids[0]].cam_from_world.rotation;
        let mut acc = nalgebra::Vector4::<f64>::zeros();
        for id in &ids {
            let q = truth[id].rotation.inverse() * segment.images[id].cam_from_world.rotation;
            let v = q.into_inner().coords;
            acc += if v.dot(&q0.into_inner().coords) < 0.0 {
                -v
            } else {
                v
            };
        }
        let world = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(acc));
        let mut rot_errors: Vec<f64> = ids
            .iter()
            .map(|id| {
                let r = segment.images[id].cam_from_world.rotation * world.inverse();
                r.angle_to(&truth[id].rotation).to_degrees()
            })
            .collect();
        rot_errors.sort_by(f64::total_cmp);
        let rms = (src
            .iter()
            .zip(&dst)
            .map(|(s, d)| (sim.transform_point(s) - d).norm_squared())
            .sum::<f64>()
            / src.len() as f64)
            .sqrt();
        let mut sorted = ids.clone();
        sorted.sort_unstable();
        let path: f64 = sorted
            .windows(2)
            .map(|w| (truth[&w[1]].center() - truth[&w[0]].center()).norm())
            .sum();
        Some((rot_errors[rot_errors.len() / 2], rms, path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn opts() -> MapperOptions {
        MapperOptions {
            ba_global_freeze_min_images: 40,
            ba_global_recent_images: 3,
            ba_global_freeze_tolerance_px: 0.1,
            ba_global_max_interval: 20,
            ba_global_max_local_motion_px: 5.0,
            ba_global_images_ratio: 1.1,
            ba_global_points_ratio: 1.3,
            ba_global_full_images_ratio: 1.1,
            ba_global_intrinsics_ratio: 2.0,
            ..Default::default()
        }
    }

    fn settle_at(images: usize, points: usize) -> Settle {
        let ids: Vec<u32> = (0..images as u32).collect();
        Settle::new(&ids, points)
    }

    #[test]
    fn small_models_use_the_growth_ratios_with_full_global_bas() {
        let o = opts();
        let s = settle_at(20, 1000);
        // 21 < 1.1 * 20 = 22 and 1299 < 1.3 * 1000: nothing due.
        assert_eq!(s.due(&o, 21, 1299, true), None);
        assert_eq!(
            s.due(&o, 22, 1000, false),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        assert_eq!(
            s.due(&o, 21, 1300, false),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        // Loops and local motion do not matter below the freezing size.
        let mut s = s;
        s.loop_pending = true;
        s.local_motion = 100.0;
        assert_eq!(s.due(&o, 21, 1000, false), None);
    }

    #[test]
    fn large_models_get_frozen_global_bas_by_ratio_interval_and_local_motion() {
        let o = opts();
        let mut s = settle_at(300, 50_000);
        s.last_intrinsics_images = 200;
        // 319 images: below 1.1 x 300 and under the 20-image interval.
        assert_eq!(s.due(&o, 319, 50_000, false), None);
        assert_eq!(s.due(&o, 320, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(s.due(&o, 301, 65_000, false), Some(GlobalBaKind::Frozen));
        s.local_motion = 4.99;
        assert_eq!(s.due(&o, 301, 50_000, false), None);
        s.local_motion = 5.0;
        assert_eq!(s.due(&o, 301, 50_000, false), Some(GlobalBaKind::Frozen));
        s.done(GlobalBaKind::Frozen, 301, 50_100);
        assert_eq!(s.local_motion, 0.0);
        assert_eq!(
            (s.last_images, s.last_points, s.last_full_images),
            (301, 50_100, 300)
        );
        assert_eq!(s.due(&o, 320, 50_100, false), None);
        assert_eq!(s.due(&o, 321, 50_100, false), Some(GlobalBaKind::Frozen));
    }

    #[test]
    fn loops_and_intrinsics_make_full_global_bas_at_most_at_their_ratios() {
        let o = opts();
        let mut s = settle_at(300, 50_000);
        s.loop_pending = true;
        // Full only once the model is 1.1x the last full BA's; until then a pending loop
        // changes nothing.
        assert_eq!(s.due(&o, 329, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(
            s.due(&o, 330, 50_000, false),
            Some(GlobalBaKind::Full { intrinsics: false })
        );
        s.done(GlobalBaKind::Full { intrinsics: false }, 330, 50_000);
        assert!(!s.loop_pending);
        assert_eq!((s.last_full_images, s.last_intrinsics_images), (330, 300));
        // Intrinsics: at 2x the images of their last refinement, and only when refined at all.
        assert_eq!(s.due(&o, 599, 50_000, true), Some(GlobalBaKind::Frozen));
        assert_eq!(s.due(&o, 600, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(
            s.due(&o, 600, 50_000, true),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        s.done(GlobalBaKind::Full { intrinsics: true }, 600, 50_000);
        assert_eq!(s.last_intrinsics_images, 600);
    }

    #[test]
    fn recent_images_and_their_points_never_settle() {
        let o = opts(); // 3 recent images
        let mut s = settle_at(10, 0); // images 0..9 registered in order
        assert!(!s.is_recent(6, &o));
        assert!(s.is_recent(7, &o) && s.is_recent(9, &o));
        assert!(s.is_recent(99, &o), "not registered: never frozen");
        // Settled: old and its last update below the tolerance.
        assert!(!s.image_settled(2, &o), "never refined");
        s.image_motion.insert(2, 0.099);
        s.image_motion.insert(3, 0.1);
        s.image_motion.insert(8, 0.0);
        assert!(s.image_settled(2, &o));
        assert!(!s.image_settled(3, &o), "moved by the tolerance");
        assert!(!s.image_settled(8, &o), "recent");
        s.point_motion.insert(5, 0.01);
        assert!(s.point_settled(5, &[(1, 0), (6, 4)], &o));
        assert!(
            !s.point_settled(5, &[(1, 0), (7, 4)], &o),
            "seen by a recent image"
        );
        assert!(!s.point_settled(6, &[(1, 0), (2, 4)], &o), "never refined");
        // Registering moves the recent window.
        s.register(10);
        assert!(!s.is_recent(7, &o) && s.is_recent(8, &o));
    }

    #[test]
    fn pose_motion_is_the_rotation_angle_plus_the_centre_shift_over_depth_in_pixels() {
        let old = Rigid3::identity();
        let rot = Rigid3::new(
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.002),
            Vector3::zeros(),
        );
        assert!((pose_motion_px(&old, &rot, 10.0, 100.0) - 0.2).abs() < 1e-12);
        // Identity rotation, centre moved by 0.5 at depth 10 and focal 100: 5 px.
        let moved = Rigid3::new(UnitQuaternion::identity(), Vector3::new(0.0, 0.3, -0.4));
        assert!((pose_motion_px(&old, &moved, 10.0, 100.0) - 5.0).abs() < 1e-12);
        assert_eq!(pose_motion_px(&moved, &moved, 10.0, 100.0), 0.0);
    }
}
