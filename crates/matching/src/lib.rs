//! endosfm-matching: pair selection for video, mutual-nearest-neighbour matching, geometric
//! verification into COLMAP `two_view_geometries`, guided matching and the paper's matching
//! metrics.
//!
//! * Pair selection ([`PairMode`], [`select_pairs`]): sequential / quadratic / exhaustive / retrieval (VLAD) / match-list pairs.
//! * [`match_descriptors`]: MNN on L2-normalised descriptors as a blocked matrix product.
//! * [`verify_pair`]: E/F/H LO-RANSAC on rays with COLMAP's model selection and config codes.
//! * [`guided_match`]: epipolar-guided re-matching.
//! * [`match_predicted`]: mutual NN searched around positions predicted by a measured flow (video pairs).
//! * [`match_keyframes`]: keyframes chosen by measured motion, and the pairs they need.
//! * [`match_images`]: the whole `endosfm match` run on a [`MatchStore`].
//! * The store traits: what the stage reads ([`FeatureSource`]) and writes ([`MatchStore`]), one image
//!   or one chunk of pairs at a time; `endosfm-controllers` implements them over a database.
//! * [`evaluate_matches`]: features per image, inliers, grid coverage, pGT inliers, rotation errors.
//! * [`refine_pairs`]: sub-pixel keypoint refinement by patch alignment over all verified pairs.
//!
//! The crate does no database I/O: it uses `endosfm-colmap`'s plain data types (cameras,
//! images, keypoints, descriptors, two-view geometries, the reference `Reconstruction`) only.

#![deny(missing_docs)]

mod error;
mod guided;
mod keyframes;
mod matcher;
mod metrics;
mod mnn_int8;
mod pairs;
mod pipeline;
mod predicted;
mod refine;
mod store;
mod verify;

pub use error::MatchError;
pub use guided::guided_match;
pub use keyframes::{match_keyframes, KeyframeOptions, KeyframeRun, Role};
pub use matcher::{
    match_descriptors, match_descriptors_f32, match_quality, DescriptorFormat, DescriptorSet,
    MatchOptions,
};
pub use metrics::{
    evaluate_matches, reference_poses, specular_flags, MatchMetrics, MetricsInput, MetricsReport,
};
pub use pipeline::{
    match_images, pair_seed, select_pairs, MatchingOptions, MatchingSummary, PairMode, PairOptions,
};
pub use predicted::{match_predicted, PredictedOptions};
pub use refine::{
    pairs_to_refine, refine_pairs, FrameError, RefineInput, RefineOptions, RefineSummary,
    Refinement,
};
pub use store::{FeatureSource, MatchStore, PairRecord};
pub use verify::{verify_pair, Verification, VerifyOptions};
