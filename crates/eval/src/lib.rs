//! Evaluation of endosfm's outputs: robust Sim3 alignment of trajectories, ground-truth metrics
//! (ATE, RTE, ROT as SimCol3D defines them; rotation-error percentiles as in the E-SuperPoint paper),
//! and robust statistics shared by every report.

pub mod align;
pub mod stats;
pub mod trajectory;

pub use align::{robust_sim3, AlignOptions, Alignment};
pub use trajectory::{errors_given_alignment, trajectory_errors, PosePair, TrajectoryErrors};
