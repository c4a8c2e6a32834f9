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
//!
//! One step per (private) module, each with unit tests on small synthetic scenes of exact ground
//! truth (`test_scene`):
//! `initial_pair`, `next_image` (choice), `registration`, `triangulate` (new points,
//! retriangulation, track completion and merging), `filtering`, `bundle` (local and global BA)
//! on the schedule of `settle`, and `segment_merge` (Sim3). This module holds the public types,
//! the run's shared state (`Run`) and the controller loop ([`IncrementalMapper::run`],
//! `Run::grow`); `state` keeps a segment's bookkeeping consistent.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use endosfm_geometry::{Camera, Rigid3};
use endosfm_progress::Progress;
use nalgebra::{Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::correspondence::Observation;
use crate::input::MapperInput;

mod bundle;
mod filtering;
mod id_table;
mod initial_pair;
mod next_image;
mod options;
mod registration;
mod segment_merge;
mod settle;
mod state;
mod stats;
#[cfg(test)]
mod test_scene;
mod triangulate;

use id_table::IdTable;
pub use options::MapperOptions;
use settle::{GlobalBaKind, Settle};
use stats::summarize;
pub use stats::{EmptyReason, MapperStats, SegmentSummary};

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

/// A closed segment's note for the progress report.
fn segment_note(progress: &dyn Progress, num_images: usize, kept: bool) {
    let verdict = if kept { "kept" } else { "dropped" };
    progress.set_note(&format!("segment of {num_images} frames {verdict}"));
}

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
    /// result carries its reason. `progress` counts the images registered (all segments
    /// together) out of the input's, its note says what became of the last closed segment.
    pub fn run(&self, input: &MapperInput, progress: &dyn Progress) -> MapperOutput {
        let t0 = Instant::now();
        let mut run = Run::new(input, &self.options);
        progress.set_total(input.images.len() as u64);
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
                    // A segment whose points filtering removed is no model, however many
                    // images it registered on the way (a focal length that drifted under
                    // near-degenerate motion, points lost to the angle limit).
                    let per_image = seg.num_observations() as f64 / seg.images.len() as f64;
                    if per_image >= MIN_OBSERVATIONS_PER_IMAGE {
                        segment_result = Some((seg, pair));
                        break;
                    }
                    tracing::warn!(
                        "dropped a segment of {} images with {} points ({per_image:.1} \
                         observations per image, fewer than {MIN_OBSERVATIONS_PER_IMAGE}); for a \
                         camera whose intrinsics are estimated, `--refine-intrinsics no` may help",
                        seg.images.len(),
                        seg.points.len()
                    );
                }
                run.stats.num_dropped_segments += 1;
                segment_note(progress, seg.images.len(), false);
            }
            let Some((seg, pair)) = segment_result else {
                break;
            };
            for &id in seg.images.keys() {
                run.used.insert(id);
            }
            total_registered += seg.images.len();
            segment_note(progress, seg.images.len(), true);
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
    /// Cameras whose intrinsics diverged in a global BA: kept constant from then on.
    diverged_intrinsics: BTreeSet<u32>,
    /// Each input image's position in id order: per-image counters and flags of the hot loops
    /// are vectors indexed by it, whatever the ids.
    slots: std::sync::Arc<IdTable<usize>>,
}

/// Pixel distance between `keypoint` and the projection of `xyz` (infinite where it has none).
fn reprojection_error(
    camera: &Camera,
    pose: &Rigid3,
    keypoint: &Vector2<f32>,
    xyz: &Vector3<f64>,
) -> f64 {
    match camera.project(&pose.transform_point(xyz)) {
        Some(uv) => (uv - keypoint.cast::<f64>()).norm(),
        None => f64::INFINITY,
    }
}

/// A kept segment has at least this many observations per registered image on average.
const MIN_OBSERVATIONS_PER_IMAGE: f64 = 10.0;

impl<'a> Run<'a> {
    pub(super) fn new(input: &'a MapperInput, opts: &'a MapperOptions) -> Self {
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
            diverged_intrinsics: BTreeSet::new(),
            slots: std::sync::Arc::new(IdTable::new(
                input.images.keys().enumerate().map(|(k, &id)| (id, k)),
                input.images.len(),
            )),
        };
        let t = Instant::now();
        let ids: Vec<u32> = input.images.keys().copied().collect();
        for id in ids {
            run.update_bearings(id);
        }
        run.stats.time_load_s = t.elapsed().as_secs_f64();
        run
    }

    pub(super) fn update_bearings(&mut self, image_id: u32) {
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

    pub(super) fn focal(&self, image_id: u32) -> f64 {
        let cam_id = self.input.images[&image_id].camera_id;
        self.cameras[&cam_id].mean_focal_length().max(1e-9)
    }

    pub(super) fn bearing(&self, obs: Observation) -> Option<Vector3<f64>> {
        let v = self.bearings.get(&obs.0)?.get(obs.1 as usize)?;
        if v[0].is_nan() {
            return None;
        }
        Some(Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64).normalize())
    }

    /// Pixel reprojection error of `xyz` at observation `obs` with pose `pose`.
    pub(super) fn reproj_error(&self, pose: &Rigid3, obs: Observation, xyz: &Vector3<f64>) -> f64 {
        let im = &self.input.images[&obs.0];
        reprojection_error(
            &self.cameras[&im.camera_id],
            pose,
            &im.keypoints[obs.1 as usize],
            xyz,
        )
    }

    pub(super) fn grow(
        &mut self,
        mut seg: Segment,
        progress: &dyn Progress,
        base: usize,
    ) -> Segment {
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
            progress.set_done((base + seg.images.len()) as u64);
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

    pub(super) fn global_refinement(&mut self, seg: &mut Segment, kind: GlobalBaKind) {
        for _ in 0..2 {
            let scope = self.guarded_global_ba(seg, kind);
            let t = Instant::now();
            let removed = self.filter_points(seg, scope.as_ref().map(|s| &s.1));
            let filter_s = t.elapsed().as_secs_f64();
            self.stats.time_filter_s += filter_s;
            let t = Instant::now();
            let mut changed = self.retriangulate(seg, scope.as_ref().map(|s| &s.0));
            let retriangulate_s = t.elapsed().as_secs_f64();
            changed += self.complete_and_merge(seg, scope.as_ref().map(|s| &s.1));
            self.stats.time_triangulate_s += t.elapsed().as_secs_f64();
            tracing::debug!(
                "global refinement ({kind:?}): filter {filter_s:.3} s over {} points, retriangulate {retriangulate_s:.3} s over {} images, complete {:.3} s",
                scope.as_ref().map_or(seg.points.len(), |s| s.1.len()),
                scope.as_ref().map_or(seg.images.len(), |s| s.0.len()),
                t.elapsed().as_secs_f64() - retriangulate_s
            );
            // Another pass only when filtering and retriangulation changed more than 1 %.
            if removed + changed < seg.num_observations() / 100 + 1 {
                break;
            }
        }
        self.settle.done(kind, seg.images.len(), seg.points.len());
    }
}
