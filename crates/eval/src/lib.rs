//! Evaluation of endosfm's outputs: robust Sim3 alignment of trajectories, model-against-model
//! comparison (e.g. endosfm against a COLMAP SIFT run), ground-truth metrics (ATE, RTE, ROT as
//! SimCol3D defines them; rotation-error percentiles as in the E-SuperPoint paper), text reports,
//! the run page (`report_page`: one self-contained HTML file) and robust statistics shared by every
//! report ([`endosfm_geometry::stats`]). [`report`], [`report_page`] and [`figures`] are namespaces of
//! their own: text tables, the HTML page and the PNG charts.

#![deny(missing_docs)]

mod align;
mod compare;
pub mod figures;
mod ground_truth;
mod nearest;
pub mod report;
pub mod report_page;
mod surface;
mod trajectory;

use std::path::PathBuf;

pub use align::{robust_sim3, AlignOptions, Alignment};
pub use compare::{
    compare, load_segments, registered_names, shared_pose_pairs, Comparison, ModelStats, Segment,
    SegmentComparison,
};
pub use ground_truth::{
    add_surface_errors, evaluate as evaluate_ground_truth, load_ground_truth, GroundTruthReport,
    SegmentAccuracy, ROTATION_PERCENTILES,
};
pub use surface::{surface_errors, SurfaceErrors, WallTruth};
pub use trajectory::{
    errors_given_alignment, pose_alignment, pose_pairs_by_id, trajectory_errors, PosePair,
    TrajectoryErrors,
};

/// What can go wrong loading what is to be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{}: no such file or folder", .0.display())]
    /// The file or folder does not exist.
    NotFound(PathBuf),
    #[error("{}: no COLMAP model here (expected cameras.bin/.txt, or sparse/N/ or N/ subfolders holding models)", .0.display())]
    /// No COLMAP model where one was expected.
    NoModel(PathBuf),
    #[error(transparent)]
    /// Reading a COLMAP file failed.
    Colmap(#[from] endosfm_colmap::Error),
    #[error("{0}")]
    /// Input that cannot be evaluated, with why.
    Invalid(String),
}
