//! What a run reports: per-segment summaries, stage timings and counters, why a run is empty.

use serde::Serialize;

use super::Segment;
use crate::input::MapperInput;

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
    /// Cameras whose intrinsics refinement diverged and was undone (kept constant after).
    pub num_intrinsics_diverged: usize,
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
                "the database has no verified image pairs (no two images share enough geometrically verified matches, or 'endosfm match' has not run)",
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

pub(super) fn summarize(
    index: usize,
    seg: &Segment,
    pair: (u32, u32),
    input: &MapperInput,
) -> SegmentSummary {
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
