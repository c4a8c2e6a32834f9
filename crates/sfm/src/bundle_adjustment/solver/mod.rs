//! Levenberg-Marquardt on the Schur complement of the points (Ceres' SPARSE_SCHUR / DENSE_SCHUR).
//!
//! Parameter blocks on the camera side: one 6-vector per variable image pose (rotation update
//! δθ applied on the left, R ← exp(δθ) R, and translation update t ← t + δt) and one per refined
//! camera intrinsics; 3-vectors for variable points. Each LM step eliminates the points, solves the
//! reduced camera system S δc = b with a dense or sparse Cholesky (the sparse symbolic factorisation
//! is built once per solve and reused), and back-substitutes the point updates.
//!
//! Layout: this module holds the data types, the per-residual kernels and the LM loop
//! ([`solve`]); `setup` builds the fixed structure of a solve ([`Setup`]), `linearize` the cost
//! and the linearisation, `schur` one step (Schur elimination, reduced-system solve,
//! back-substitution).
//!
//! Reductions are done over a fixed number of contiguous point chunks, summed in chunk order, so
//! results do not depend on the thread count or on rayon's scheduling.

// Small fixed-size kernels index several arrays with one loop variable; iterators would obscure them.
#![allow(clippy::needless_range_loop)]

use std::time::Instant;

use endosfm_geometry::{Camera, Rigid3};
use faer::sparse::linalg::cholesky::SymbolicCholesky;
use faer::sparse::SymbolicSparseColMat;
use faer::Mat;
use nalgebra::{Vector2, Vector3};

use super::loss::LossFunction;
use super::problem::{
    BaError, BaObservation, BaOptions, BaProblem, BaSelection, BaSummary, LinearSolverType,
    SolverOptions, Termination,
};

mod linearize;
mod schur;
mod setup;
#[cfg(test)]
mod tests;

const RES_CHUNK: usize = 4096;

/// One residual block (an observation that takes part), assembled on the fly from the problem's
/// observation and the per-image tables of [`Setup`] (nothing per residual is stored but its
/// observation index).
#[derive(Debug, Clone, Copy)]
struct Res {
    image: u32,
    point: u32,
    camera: u32,
    pose_block: u32, // NONE when the pose is constant
    int_block: u32,  // NONE when the intrinsics are constant
    uv: Vector2<f64>,
}

const NONE: u32 = u32::MAX;

/// Residual and Jacobian columns (robust-corrected, gauge-masked) of one residual block. Stored
/// per residual only within the [`JacobianCache`] budget; otherwise each pass that needs them
/// (linearisation, Schur elimination, back-substitution) recomputes them point by point at the
/// linearisation point with [`Solver::eval_residual`], the same deterministic arithmetic every
/// time, so every pass sees bit-identical values either way.
#[derive(Debug, Clone, Copy, Default)]
struct ResJac {
    r: [f64; 2],
    jpose: [[f64; 2]; 6],
    jpt: [[f64; 2]; 3],
}

#[derive(Debug, Clone, Copy, Default)]
struct PointData {
    v: [[f64; 3]; 3], // undamped JᵀJ block
    gp: [f64; 3],     // gradient Jᵀr
    vinv: [[f64; 3]; 3],
}

#[derive(Debug, Clone, Copy)]
struct Block {
    offset: usize,
    size: usize,
}

/// Block-sparse lower triangle of the reduced camera system.
struct BlockPattern {
    /// For block column b: sorted row blocks a ≥ b and the value offset of pair (a, b).
    cols: Vec<Vec<(u32, usize)>>,
    num_values: usize,
}

impl BlockPattern {
    #[inline]
    fn offset(&self, a: u32, b: u32) -> usize {
        let col = &self.cols[b as usize];
        let i = col
            .binary_search_by_key(&a, |&(r, _)| r)
            .expect("pair in pattern");
        col[i].1
    }
}

enum Factor {
    Dense,
    Sparse {
        pattern: SymbolicSparseColMat<usize>,
        src: Vec<usize>,
        symbolic: SymbolicCholesky<usize>,
    },
}

struct Setup {
    /// Problem observation index of each residual block, sorted by (point, image); residual k
    /// is [`Setup::res`]`(obs, k)`.
    order: Vec<u32>,
    /// Camera of each problem image.
    image_camera: Vec<u32>,
    /// Participating points (problem indices) and CSR into `order` (sorted by point).
    pts: Vec<u32>,
    pt_ptr: Vec<usize>,
    /// Variable-slot of each participating point, NONE when constant.
    pt_var: Vec<u32>,
    /// Order in which the Schur elimination visits the points of each reduction chunk: chunk
    /// `ci` is `elim_order[ci·cl..]` (indices within the chunk), sorted by the point's first
    /// image so that consecutive points update overlapping parts of the reduced system while
    /// they are in cache (long tracks touch O(L²) blocks each).
    elim_order: Vec<u32>,
    n_var_pts: usize,
    blocks: Vec<Block>,
    nc: usize,
    image_block: Vec<u32>,
    camera_block: Vec<u32>,
    camera_int: Vec<Vec<usize>>,
    /// Per image: pose coordinates held fixed by the gauge.
    pose_mask: Vec<[bool; 6]>,
    masked: Vec<usize>,
    nint: usize,
    pattern: BlockPattern,
    factor: Factor,
    dropped: usize,
    underconstrained: usize,
    linear_solver: LinearSolverType,
}

/// Current parameter values.
#[derive(Clone)]
struct State {
    poses: Vec<Rigid3>,
    points: Vec<Vector3<f64>>,
    cameras: Vec<Camera>,
}

#[inline]
fn skew_mul_cols(a: &nalgebra::Matrix2x3<f64>, v: &Vector3<f64>) -> [[f64; 2]; 3] {
    // Columns of A·(−[v]×): d(exp(δθ)·v)/dδθ = −[v]×.
    let m = nalgebra::Matrix3::new(0.0, v.z, -v.y, -v.z, 0.0, v.x, v.y, -v.x, 0.0);
    let p = a * m;
    [
        [p[(0, 0)], p[(1, 0)]],
        [p[(0, 1)], p[(1, 1)]],
        [p[(0, 2)], p[(1, 2)]],
    ]
}

/// Evaluates one residual with Jacobians; None if the projection is invalid.
fn eval_jac(
    cam: &Camera,
    pose: &Rigid3,
    x: &Vector3<f64>,
    uv: &Vector2<f64>,
    int_idx: &[usize],
    out: &mut ResJac,
    jint: &mut [f64],
) -> Option<f64> {
    let rx = pose.rotation * x;
    let pc = rx + pose.translation;
    let pj = cam.project_with_jacobians(&pc)?;
    let r = pj.uv - uv;
    if !(r.x.is_finite() && r.y.is_finite()) {
        return None;
    }
    out.r = [r.x, r.y];
    let a = pj.d_point;
    let jr = skew_mul_cols(&a, &rx);
    let jp = a * pose.rotation.to_rotation_matrix().matrix();
    for c in 0..3 {
        out.jpose[c] = jr[c];
        out.jpose[3 + c] = [a[(0, c)], a[(1, c)]];
        out.jpt[c] = [jp[(0, c)], jp[(1, c)]];
    }
    for (c, &i) in int_idx.iter().enumerate() {
        jint[2 * c] = pj.d_params[(0, i)];
        jint[2 * c + 1] = pj.d_params[(1, i)];
    }
    let finite = out
        .jpose
        .iter()
        .chain(out.jpt.iter())
        .flatten()
        .all(|v| v.is_finite())
        && jint.iter().all(|v| v.is_finite());
    finite.then(|| r.norm_squared())
}

fn residual_sq(cam: &Camera, pose: &Rigid3, x: &Vector3<f64>, uv: &Vector2<f64>) -> Option<f64> {
    let pc = pose.transform_point(x);
    let p = cam.project(&pc)?;
    let s = (p - uv).norm_squared();
    s.is_finite().then_some(s)
}

/// The residual block of observation `o`.
#[inline]
fn res_of(
    o: &BaObservation,
    image_camera: &[u32],
    image_block: &[u32],
    camera_block: &[u32],
) -> Res {
    let camera = image_camera[o.image];
    Res {
        image: o.image as u32,
        point: o.point as u32,
        camera,
        pose_block: image_block[o.image],
        int_block: camera_block[camera as usize],
        uv: o.uv,
    }
}

/// recomputed per point in each pass (see [`ResJac`]).
struct Solver<'a> {
    setup: &'a Setup,
    /// The problem's observations (residual k is `obs[setup.order[k]]`).
    obs: &'a [BaObservation],
    loss: LossFunction,
    pdata: Vec<PointData>,
    /// Camera-side gradient and JᵀJ diagonal at the current point.
    gc: Vec<f64>,
    diag_c: Vec<f64>,
    /// Jacobi scaling (squared column scale), camera side then point slots.
    scale_c: Vec<f64>,
    scale_p: Vec<[f64; 3]>,
    dense: Mat<f64>,
    /// The residual blocks' Jacobians at the last linearisation, when they fit the budget
    /// (`SolverOptions::jacobian_cache_bytes`); otherwise each pass re-evaluates them.
    jac_cache: Option<JacobianCache>,
    t_eval: f64,
    t_schur: f64,
    t_factor: f64,
}

/// Jacobians of every residual block, in residual order (intrinsics columns with stride 2·nint).
/// Written by [`Solver::linearize`]; the Schur elimination and back-substitution of every step
/// taken from that linearisation read them instead of re-evaluating.
struct JacobianCache {
    jac: Vec<ResJac>,
    jint: Vec<f64>,
}

impl JacobianCache {
    fn bytes(setup: &Setup) -> usize {
        setup.num_res() * (std::mem::size_of::<ResJac>() + 8 * 2 * setup.nint)
    }
}

/// `data` (`width` values per residual block, in residual order) cut at the residual blocks of
/// each point chunk of `setup`, so that the chunks, processed in parallel, write disjoint parts.
fn split_per_chunk<'x, T>(setup: &Setup, data: &'x mut [T], width: usize) -> Vec<&'x mut [T]> {
    let (cl, np) = (setup.chunk_len(), setup.pts.len());
    let mut rest = data;
    let mut out = Vec::with_capacity(np.div_ceil(cl));
    for lo in (0..np).step_by(cl) {
        let hi = (lo + cl).min(np);
        let len = (setup.pt_ptr[hi] - setup.pt_ptr[lo]) * width;
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
        out.push(head);
        rest = tail;
    }
    out
}

/// Runs bundle adjustment on `problem` in place with the blocks chosen by `selection`.
///
/// Returns the report; invalid input gives a [`BaError`] and leaves `problem` untouched.
/// A solve that does not converge (iteration limit, repeated numerical failures) still returns
/// `Ok` with the best parameters found and the reason in [`BaSummary::termination`].
pub fn solve(
    problem: &mut BaProblem,
    selection: &BaSelection,
    options: &BaOptions,
) -> Result<BaSummary, BaError> {
    let t0 = Instant::now();
    problem.validate()?;
    selection.check(problem)?;
    if !options.loss.is_valid() {
        return Err(BaError::InvalidLoss(options.loss));
    }
    let opts = &options.solver;
    let setup = Setup::new(problem, selection, options)?;
    let mut state = State {
        poses: problem.images.iter().map(|i| i.cam_from_world).collect(),
        points: problem.points.clone(),
        cameras: problem.cameras.clone(),
    };
    let mut solver = Solver::new(
        &setup,
        &problem.observations,
        options.loss,
        opts.jacobian_cache_bytes,
    );
    let mut summary = initial_summary(&setup);
    // Initial projections were checked in Setup, so linearisation succeeds.
    let t_eval = Instant::now();
    let lin0 = solver.linearize(&state);
    solver.t_eval += t_eval.elapsed().as_secs_f64();
    let Some(mut cost) = lin0 else {
        summary.total_time_s = t0.elapsed().as_secs_f64();
        summary.termination = Termination::TooManyInvalidSteps;
        return Ok(summary);
    };
    summary.initial_cost = cost;
    summary.final_cost = cost;
    if setup.num_res() == 0 || setup.num_params() == 0 {
        summary.total_time_s = t0.elapsed().as_secs_f64();
        return Ok(summary);
    }
    solver.set_jacobi_scaling(opts.jacobi_scaling);
    let t_loop = Instant::now();
    let termination = iterate(
        &mut solver,
        &setup,
        opts,
        &mut state,
        &mut cost,
        &mut summary,
    );
    summary.termination = termination;
    summary.final_cost = cost;
    let loop_time = t_loop.elapsed().as_secs_f64();
    summary.time_per_iteration_s = if summary.iterations > 0 {
        loop_time / summary.iterations as f64
    } else {
        0.0
    };
    for (i, img) in problem.images.iter_mut().enumerate() {
        img.cam_from_world = state.poses[i];
    }
    problem.points = state.points;
    problem.cameras = state.cameras;
    summary.time_evaluation_s = solver.t_eval;
    summary.time_schur_s = solver.t_schur;
    summary.time_factorization_s = solver.t_factor;
    summary.total_time_s = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// Levenberg-Marquardt iterations from `state`, linearised in `solver` with cost `cost`, until a
/// termination criterion holds (Ceres' trust-region rules); `state` and `cost` end at the last
/// accepted step, `summary` counts the iterations and steps.
fn iterate(
    solver: &mut Solver,
    setup: &Setup,
    opts: &SolverOptions,
    state: &mut State,
    cost: &mut f64,
    summary: &mut BaSummary,
) -> Termination {
    let mut radius = opts.initial_trust_region_radius;
    let mut decrease_factor = 2.0;
    let mut invalid = 0usize;
    'lm: loop {
        if solver.gradient_max_norm() <= opts.gradient_tolerance {
            break Termination::GradientTolerance;
        }
        if summary.iterations >= opts.max_num_iterations {
            break Termination::MaxIterations;
        }
        if radius < opts.min_trust_region_radius {
            break Termination::MinTrustRegionRadius;
        }
        summary.iterations += 1;
        let step = solver.solve_step(state, radius, opts);
        let reject = |radius: &mut f64, decrease_factor: &mut f64| {
            *radius /= *decrease_factor;
            *decrease_factor *= 2.0;
        };
        // A step is invalid when the solve failed, its model change is not a positive number,
        // or the cost at the candidate cannot be evaluated.
        let evaluated = 'step: {
            let Some((delta, model_change)) = step.filter(|(_, m)| m.is_finite() && *m > 0.0)
            else {
                break 'step None;
            };
            let step_norm = delta.iter().map(|x| x * x).sum::<f64>().sqrt();
            let x_norm = setup.x_norm(state);
            if step_norm <= opts.parameter_tolerance * (x_norm + opts.parameter_tolerance) {
                summary.unsuccessful_steps += 1;
                break 'lm Termination::ParameterTolerance;
            }
            let candidate = setup.apply(state, &delta);
            let t_eval = Instant::now();
            let new_cost = solver.cost(&candidate);
            solver.t_eval += t_eval.elapsed().as_secs_f64();
            new_cost.map(|c| (candidate, c, model_change))
        };
        let Some((candidate, new_cost, model_change)) = evaluated else {
            invalid += 1;
            summary.unsuccessful_steps += 1;
            if invalid > opts.max_num_consecutive_invalid_steps {
                break Termination::TooManyInvalidSteps;
            }
            reject(&mut radius, &mut decrease_factor);
            continue;
        };
        invalid = 0;
        let change = *cost - new_cost;
        if change.abs() <= opts.function_tolerance * *cost {
            if change > 0.0 {
                *state = candidate;
                *cost = new_cost;
                summary.successful_steps += 1;
            } else {
                summary.unsuccessful_steps += 1;
            }
            break Termination::FunctionTolerance;
        }
        let rho = change / model_change;
        if rho > opts.min_relative_decrease {
            *state = candidate;
            summary.successful_steps += 1;
            let t_eval = Instant::now();
            let lin = solver.linearize(state);
            solver.t_eval += t_eval.elapsed().as_secs_f64();
            match lin {
                Some(c) => *cost = c,
                None => {
                    // cost() accepted the point, so this only happens if a Jacobian is not finite.
                    *cost = new_cost;
                    break Termination::TooManyInvalidSteps;
                }
            }
            radius = (radius / (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3)))
                .min(opts.max_trust_region_radius);
            decrease_factor = 2.0;
        } else {
            summary.unsuccessful_steps += 1;
            reject(&mut radius, &mut decrease_factor);
        }
    }
}

/// The report before any iteration: the setup's counts, zero costs and times.
fn initial_summary(setup: &Setup) -> BaSummary {
    BaSummary {
        initial_cost: 0.0,
        final_cost: 0.0,
        iterations: 0,
        successful_steps: 0,
        unsuccessful_steps: 0,
        termination: Termination::NothingToOptimize,
        total_time_s: 0.0,
        time_per_iteration_s: 0.0,
        num_observations: setup.num_res(),
        num_dropped_observations: setup.dropped,
        num_parameters: setup.num_params(),
        num_camera_parameters: setup.nc - setup.masked.len(),
        num_underconstrained_points: setup.underconstrained,
        linear_solver: setup.linear_solver,
        time_evaluation_s: 0.0,
        time_schur_s: 0.0,
        time_factorization_s: 0.0,
    }
}
