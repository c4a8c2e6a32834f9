//! Sparse bundle adjustment on faer.
//!
//! The solver works on a plain [`BaProblem`] (cameras, poses, points, observations) so it can be
//! tested and benchmarked on its own. Residuals are reprojection errors in pixels, one 2-vector per
//! observation, under a robust [`LossFunction`]; the cost is ½ Σ ρ(|r|²) as in Ceres.
//!
//! - Parameter blocks: per-image pose (rotation updated on the manifold, R ← exp(δθ) R, plus
//!   translation), per-point position, per-camera intrinsics with COLMAP's `refine_focal_length`,
//!   `refine_principal_point`, `refine_extra_params` switches; any image, point or camera can be held
//!   constant or excluded through a [`BaSelection`]; the gauge is fixed by [`Gauge`].
//! - Solver: Levenberg-Marquardt with Ceres' trust-region rules (gain ratio, radius update, Jacobi
//!   scaling, function/gradient/parameter tolerances), the points eliminated by the Schur
//!   complement and the reduced camera system solved by dense Cholesky (small systems) or faer's
//!   sparse Cholesky with one symbolic factorisation per solve. Residuals and Jacobians are
//!   evaluated in parallel with rayon; reductions are deterministic.
//! - Memory: nothing is stored per observation but a 4-byte index into the problem's own
//!   observation list (sorted by point), plus its ½ρ term during linearisation only (summed in
//!   fixed blocks so that the cost is deterministic). Large problems do not store the Jacobians:
//!   linearisation (gradient, JᵀJ diagonal, point blocks), Schur elimination and back-substitution
//!   each re-evaluate them point by point at the linearisation point, bit-identical every time.
//!   Problems whose Jacobians fit `SolverOptions::jacobian_cache_bytes` (64 MiB: the mapper's local
//!   BAs and its smaller global BAs) keep them from the linearisation instead, with the same
//!   values. Per-point buffers (V, V⁻¹, gradient, Jacobi scale: 192 bytes) and camera-side
//!   (reduced system) buffers remain.
//! - [`global_bundle_adjustment`] and [`local_bundle_adjustment`] are the entry points on a plain
//!   problem; [`global_bundle_adjustment_reconstruction`] and
//!   [`local_bundle_adjustment_reconstruction`] run them on a colmap `Reconstruction` in place
//!   (through [`ReconstructionProblem`]); [`solve`] takes an explicit selection.
//!
//! [`synthetic`] generates problems with exact ground truth, [`bal`] reads and writes them in the
//! Bundle Adjustment in the Large text layout (for the Ceres comparison benchmark).

pub mod bal;
mod loss;
mod problem;
mod reconstruction;
mod solver;
pub mod synthetic;

pub use loss::LossFunction;
pub use problem::{
    refined_intrinsic_indices, BaError, BaImage, BaObservation, BaOptions, BaProblem, BaSelection,
    BaSummary, BlockState, Gauge, LinearSolverType, SolverOptions, Termination,
};
pub use reconstruction::{
    global_bundle_adjustment_reconstruction, local_bundle_adjustment_reconstruction,
    ReconstructionProblem,
};
pub use solver::solve;

/// Global BA: every image, point and camera of `problem` is refined (subject to `options`).
pub fn global_bundle_adjustment(
    problem: &mut BaProblem,
    options: &BaOptions,
) -> Result<BaSummary, BaError> {
    let selection = BaSelection::global(problem);
    solve(problem, &selection, options)
}

/// Local BA: `variable_images` and the points they see are refined, the other images observing
/// those points are held constant (see [`BaSelection::local`]).
pub fn local_bundle_adjustment(
    problem: &mut BaProblem,
    variable_images: &[usize],
    options: &BaOptions,
) -> Result<BaSummary, BaError> {
    let selection = BaSelection::local(problem, variable_images);
    solve(problem, &selection, options)
}
