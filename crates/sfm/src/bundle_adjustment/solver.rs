//! Levenberg-Marquardt on the Schur complement of the points (Ceres' SPARSE_SCHUR / DENSE_SCHUR).
//!
//! Parameter blocks on the camera side: one 6-vector per variable image pose (rotation update
//! δθ applied on the left, R ← exp(δθ) R, and translation update t ← t + δt) and one per refined
//! camera intrinsics; 3-vectors for variable points. Each LM step eliminates the points, solves the
//! reduced camera system S δc = b with a dense or sparse Cholesky (the sparse symbolic factorisation
//! is built once per solve and reused), and back-substitutes the point updates.
//!
//! Reductions are done over a fixed number of contiguous point chunks, summed in chunk order, so
//! results do not depend on the thread count or on rayon's scheduling.

// Small fixed-size kernels index several arrays with one loop variable; iterators would obscure them.
#![allow(clippy::needless_range_loop)]

use std::time::Instant;

use endosfm_geometry::{Camera, Rigid3};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, SymbolicCholesky};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Mat, MatMut, Side};
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};
use rayon::prelude::*;

use super::loss::{Corrector, LossFunction};
use super::problem::{
    refined_intrinsic_indices, BaError, BaObservation, BaOptions, BaProblem, BaSelection,
    BaSummary, BlockState, Gauge, LinearSolverType, Termination,
};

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

impl Setup {
    /// Residual block `k` (in point order); `obs` is the problem's observation list.
    #[inline]
    fn res(&self, obs: &[BaObservation], k: usize) -> Res {
        res_of(
            &obs[self.order[k] as usize],
            &self.image_camera,
            &self.image_block,
            &self.camera_block,
        )
    }

    /// Number of residual blocks.
    fn num_res(&self) -> usize {
        self.order.len()
    }

    fn new(problem: &BaProblem, sel: &BaSelection, options: &BaOptions) -> Result<Self, BaError> {
        let mut image_state = sel.images.clone();
        if !options.refine_poses {
            for s in image_state.iter_mut() {
                if *s == BlockState::Variable {
                    *s = BlockState::Constant;
                }
            }
        }
        let mut point_state = sel.points.clone();
        if !options.refine_points {
            for s in point_state.iter_mut() {
                if *s == BlockState::Variable {
                    *s = BlockState::Constant;
                }
            }
        }

        // Residual blocks whose initial projection is valid, sorted by point.
        if u32::try_from(problem.observations.len()).is_err() {
            return Err(BaError::TooManyObservations(problem.observations.len()));
        }
        let mut obs_idx: Vec<u32> = Vec::with_capacity(problem.observations.len());
        let mut dropped = 0;
        for (k, o) in problem.observations.iter().enumerate() {
            if image_state[o.image] == BlockState::Excluded
                || point_state[o.point] == BlockState::Excluded
            {
                continue;
            }
            let img = &problem.images[o.image];
            if residual_sq(
                &problem.cameras[img.camera],
                &img.cam_from_world,
                &problem.points[o.point],
                &o.uv,
            )
            .is_none()
            {
                dropped += 1;
                continue;
            }
            obs_idx.push(k as u32);
        }
        obs_idx.sort_by_key(|&k| {
            let o = &problem.observations[k as usize];
            (o.point, o.image)
        });

        let n_img = problem.images.len();
        let mut img_used = vec![false; n_img];
        for &k in &obs_idx {
            img_used[problem.observations[k as usize].image] = true;
        }

        // Gauge: hold the first variable image constant, fix the scale through one translation
        // coordinate of a second one.
        let mut pose_mask = vec![[false; 6]; n_img];
        let mut const_pts = 0usize;
        {
            let mut last = usize::MAX;
            for &k in &obs_idx {
                let p = problem.observations[k as usize].point;
                if p != last && point_state[p] == BlockState::Constant {
                    const_pts += 1;
                }
                last = p;
            }
        }
        if options.gauge == Gauge::TwoImages && const_pts < 3 {
            let participating: Vec<usize> = (0..n_img).filter(|&i| img_used[i]).collect();
            let mut constants: Vec<usize> = participating
                .iter()
                .copied()
                .filter(|&i| image_state[i] == BlockState::Constant)
                .collect();
            let variables: Vec<usize> = participating
                .iter()
                .copied()
                .filter(|&i| image_state[i] == BlockState::Variable)
                .collect();
            let mut var_iter = variables.iter();
            if constants.is_empty() {
                if let Some(&first) = var_iter.next() {
                    pose_mask[first] = [true; 6];
                    constants.push(first);
                }
            }
            if constants.len() == 1 {
                let c_ref = problem.images[constants[0]].cam_from_world.center();
                for &i in var_iter {
                    let pose = &problem.images[i].cam_from_world;
                    let baseline = pose.rotation * (c_ref - pose.center());
                    if baseline.norm() > 1e-12 * (1.0 + c_ref.norm()) {
                        let (k, _) = baseline.iamax_full();
                        pose_mask[i][3 + k] = true;
                        break;
                    }
                }
            }
        }

        // Camera-side blocks: poses first, then intrinsics.
        let mut blocks = Vec::new();
        let mut nc = 0usize;
        let mut image_block = vec![NONE; n_img];
        for i in 0..n_img {
            if img_used[i] && image_state[i] == BlockState::Variable && pose_mask[i] != [true; 6] {
                image_block[i] = blocks.len() as u32;
                blocks.push(Block {
                    offset: nc,
                    size: 6,
                });
                nc += 6;
            }
        }
        let mut cam_used = vec![false; problem.cameras.len()];
        for i in 0..n_img {
            if img_used[i] {
                cam_used[problem.images[i].camera] = true;
            }
        }
        let mut camera_block = vec![NONE; problem.cameras.len()];
        let mut camera_int = vec![Vec::new(); problem.cameras.len()];
        let mut nint = 0;
        for (c, cam) in problem.cameras.iter().enumerate() {
            if !cam_used[c] || sel.constant_cameras[c] {
                continue;
            }
            let idx = refined_intrinsic_indices(cam.model, options);
            if idx.is_empty() {
                continue;
            }
            camera_block[c] = blocks.len() as u32;
            blocks.push(Block {
                offset: nc,
                size: idx.len(),
            });
            nc += idx.len();
            nint = nint.max(idx.len());
            camera_int[c] = idx;
        }
        let mut masked = Vec::new();
        for i in 0..n_img {
            if image_block[i] != NONE {
                let off = blocks[image_block[i] as usize].offset;
                for k in 0..6 {
                    if pose_mask[i][k] {
                        masked.push(off + k);
                    }
                }
            }
        }

        let image_camera: Vec<u32> = problem.images.iter().map(|i| i.camera as u32).collect();
        let order = obs_idx;
        let res_at = |k: usize| {
            res_of(
                &problem.observations[order[k] as usize],
                &image_camera,
                &image_block,
                &camera_block,
            )
        };

        let mut pts = Vec::new();
        let mut pt_ptr = vec![0usize];
        let mut pt_var = Vec::new();
        let mut n_var_pts = 0;
        for k in 0..order.len() {
            let r = res_at(k);
            if pts.last() != Some(&r.point) {
                if k > 0 {
                    pt_ptr.push(k);
                }
                pts.push(r.point);
                if point_state[r.point as usize] == BlockState::Variable {
                    pt_var.push(n_var_pts as u32);
                    n_var_pts += 1;
                } else {
                    pt_var.push(NONE);
                }
            }
        }
        if !order.is_empty() {
            pt_ptr.push(order.len());
        }

        // Pattern of the reduced camera system (lower block triangle).
        let mut cols: Vec<Vec<u32>> = vec![Vec::new(); blocks.len()];
        let mut scratch: Vec<u32> = Vec::new();
        for (j, w) in pt_ptr.windows(2).enumerate() {
            scratch.clear();
            for r in (w[0]..w[1]).map(res_at) {
                for b in [r.pose_block, r.int_block] {
                    if b != NONE {
                        scratch.push(b);
                    }
                }
                if r.pose_block != NONE && r.int_block != NONE {
                    let (a, b) = (r.pose_block.max(r.int_block), r.pose_block.min(r.int_block));
                    cols[b as usize].push(a);
                }
            }
            scratch.sort_unstable();
            scratch.dedup();
            if pt_var[j] != NONE {
                for (x, &b) in scratch.iter().enumerate() {
                    for &a in &scratch[x..] {
                        cols[b as usize].push(a);
                    }
                }
            } else {
                for &b in scratch.iter() {
                    cols[b as usize].push(b);
                }
            }
        }
        let mut num_values = 0;
        let mut pcols = Vec::with_capacity(blocks.len());
        for (b, col) in cols.iter_mut().enumerate() {
            col.push(b as u32); // diagonal block always present (damping)
            col.sort_unstable();
            col.dedup();
            let mut v = Vec::with_capacity(col.len());
            for &a in col.iter() {
                v.push((a, num_values));
                num_values += blocks[a as usize].size * blocks[b].size;
            }
            pcols.push(v);
        }
        drop(cols);
        let pattern = BlockPattern {
            cols: pcols,
            num_values,
        };

        let linear_solver = match options.solver.linear_solver {
            LinearSolverType::Auto => {
                if nc <= options.solver.max_dense_camera_params {
                    LinearSolverType::DenseSchur
                } else {
                    LinearSolverType::SparseSchur
                }
            }
            other => other,
        };
        let factor = if linear_solver == LinearSolverType::SparseSchur && nc > 0 {
            build_sparse(&blocks, &pattern, nc)?
        } else {
            Factor::Dense
        };

        // Points whose depth is unconstrained: < 2 distinct centres or rays within 0.01°.
        let mut underconstrained = 0;
        let min_cos = (0.01f64.to_radians()).cos();
        for (j, w) in pt_ptr.windows(2).enumerate() {
            if pt_var[j] == NONE {
                continue;
            }
            let x = problem.points[pts[j] as usize];
            let rays: Vec<Vector3<f64>> = (w[0]..w[1])
                .map(res_at)
                .map(|r| problem.images[r.image as usize].cam_from_world.center() - x)
                .filter(|d| d.norm() > 0.0)
                .map(|d| d.normalize())
                .collect();
            let mut ok = false;
            'outer: for a in 0..rays.len() {
                for b in a + 1..rays.len() {
                    if rays[a].dot(&rays[b]) < min_cos {
                        ok = true;
                        break 'outer;
                    }
                }
            }
            if !ok {
                underconstrained += 1;
            }
        }

        let mut setup = Self {
            order,
            image_camera,
            pts,
            pt_ptr,
            pt_var,
            elim_order: Vec::new(),
            n_var_pts,
            blocks,
            nc,
            image_block,
            camera_block,
            camera_int,
            pose_mask,
            masked,
            nint,
            pattern,
            factor,
            dropped,
            underconstrained,
            linear_solver,
        };
        let cl = setup.chunk_len();
        let first_image =
            |j: usize| problem.observations[setup.order[setup.pt_ptr[j]] as usize].image;
        let mut elim_order = Vec::with_capacity(setup.pts.len());
        for lo in (0..setup.pts.len()).step_by(cl) {
            let hi = (lo + cl).min(setup.pts.len());
            let mut local: Vec<u32> = (0..(hi - lo) as u32).collect();
            local.sort_by_key(|&x| (first_image(lo + x as usize), x));
            elim_order.extend_from_slice(&local);
        }
        setup.elim_order = elim_order;
        Ok(setup)
    }

    fn num_params(&self) -> usize {
        self.nc - self.masked.len() + 3 * self.n_var_pts
    }

    /// Number of contiguous point chunks for reductions: fixed by the problem, not the machine.
    fn num_chunks(&self) -> usize {
        let bytes = 8 * (self.pattern.num_values + self.nc).max(1);
        (32usize << 20)
            .div_ceil(bytes)
            .clamp(2, 8)
            .min(self.pts.len().max(1))
    }

    fn chunk_len(&self) -> usize {
        self.pts.len().div_ceil(self.num_chunks()).max(1)
    }
}

fn build_sparse(blocks: &[Block], pattern: &BlockPattern, nc: usize) -> Result<Factor, BaError> {
    // Column-major lower triangle; `src` maps each CSC value to its block-storage slot.
    let mut col_ptr = Vec::with_capacity(nc + 1);
    let mut row_idx = Vec::new();
    let mut src = Vec::new();
    col_ptr.push(0usize);
    for (b, col) in pattern.cols.iter().enumerate() {
        let bb = blocks[b];
        for q in 0..bb.size {
            for &(a, off) in col {
                let ba = blocks[a as usize];
                let start = if a as usize == b { q } else { 0 };
                for r in start..ba.size {
                    row_idx.push(ba.offset + r);
                    src.push(off + r * bb.size + q);
                }
            }
            col_ptr.push(row_idx.len());
        }
    }
    let pattern = SymbolicSparseColMat::new_checked(nc, nc, col_ptr, None, row_idx);
    // faer's defaults (AMD ordering), as `SymbolicLlt::try_new` uses.
    let symbolic = factorize_symbolic_cholesky(
        pattern.as_ref(),
        Side::Lower,
        Default::default(),
        Default::default(),
    )
    .map_err(|e| BaError::Symbolic(format!("{e:?}")))?;
    Ok(Factor::Sparse {
        pattern,
        src,
        symbolic,
    })
}

/// Working buffers of one solve. Nothing is stored per residual block: the Jacobians are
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

impl<'a> Solver<'a> {
    fn new(
        setup: &'a Setup,
        obs: &'a [BaObservation],
        loss: LossFunction,
        jacobian_cache_bytes: usize,
    ) -> Self {
        let jac_cache =
            (JacobianCache::bytes(setup) <= jacobian_cache_bytes).then(|| JacobianCache {
                jac: vec![ResJac::default(); setup.num_res()],
                jint: vec![0.0; setup.num_res() * 2 * setup.nint],
            });
        let dense = if setup.factor_is_dense() {
            Mat::zeros(setup.nc, setup.nc)
        } else {
            Mat::zeros(0, 0)
        };
        Self {
            setup,
            obs,
            loss,
            pdata: vec![PointData::default(); setup.pts.len()],
            gc: vec![0.0; setup.nc],
            diag_c: vec![0.0; setup.nc],
            scale_c: vec![1.0; setup.nc],
            scale_p: vec![[1.0; 3]; setup.pts.len()],
            dense,
            jac_cache,
            t_eval: 0.0,
            t_schur: 0.0,
            t_factor: 0.0,
        }
    }

    /// Cost ½Σρ at `state`; None if any residual is invalid.
    fn cost(&self, st: &State) -> Option<f64> {
        let s = self.setup;
        let obs = self.obs;
        let loss = self.loss;
        let partial: Vec<Option<f64>> = s
            .order
            .par_chunks(RES_CHUNK)
            .map(|chunk| {
                let mut c = 0.0;
                for &oi in chunk {
                    let o = &obs[oi as usize];
                    let sq = residual_sq(
                        &st.cameras[s.image_camera[o.image] as usize],
                        &st.poses[o.image],
                        &st.points[o.point],
                        &o.uv,
                    )?;
                    c += 0.5 * loss.evaluate(sq)[0];
                }
                Some(c)
            })
            .collect();
        let mut total = 0.0;
        for p in partial {
            total += p?;
        }
        Some(total)
    }

    /// Residual and Jacobian columns of residual block `r` at `st`, robust-corrected and
    /// gauge-masked, into `j` and (intrinsics columns, 2 values each) `ji` (length 2·nint; left
    /// untouched past the block's own columns). Returns ½ρ(|r|²), or None if the projection or
    /// a derivative is invalid. Deterministic: every pass gets bit-identical values.
    #[inline]
    fn eval_residual(&self, st: &State, r: &Res, j: &mut ResJac, ji: &mut [f64]) -> Option<f64> {
        let s = self.setup;
        let idx = &s.camera_int[r.camera as usize];
        let int_idx: &[usize] = if r.int_block != NONE { idx } else { &[] };
        let mut tmp = [0.0f64; 32];
        let jint_k = &mut tmp[..2 * int_idx.len()];
        let sq = eval_jac(
            &st.cameras[r.camera as usize],
            &st.poses[r.image as usize],
            &st.points[r.point as usize],
            &r.uv,
            int_idx,
            j,
            jint_k,
        )?;
        let rho = self.loss.evaluate(sq);
        let corr = Corrector::new(sq, rho);
        let rr = j.r;
        corr.correct_jacobian_cols(rr, &mut j.jpose);
        corr.correct_jacobian_cols(rr, &mut j.jpt);
        let mut cols = [[0.0; 2]; 16];
        for c in 0..int_idx.len() {
            cols[c] = [jint_k[2 * c], jint_k[2 * c + 1]];
        }
        corr.correct_jacobian_cols(rr, &mut cols[..int_idx.len()]);
        for c in 0..int_idx.len() {
            ji[2 * c] = cols[c][0];
            ji[2 * c + 1] = cols[c][1];
        }
        let sc = corr.residual_scaling();
        j.r = [rr[0] * sc, rr[1] * sc];
        let mask = &s.pose_mask[r.image as usize];
        for c in 0..6 {
            if mask[c] || r.pose_block == NONE {
                j.jpose[c] = [0.0; 2];
            }
        }
        Some(0.5 * rho[0])
    }

    /// Residuals and Jacobians of the residual blocks of participating point `j` (blocks
    /// `pt_ptr[j]..pt_ptr[j+1]`) at `st`, into `jac` and `jint` (resized; stride 2·nint, zero
    /// past each block's own intrinsics columns). With `costs` (one entry per block of the
    /// point), each block's ½ρ is written there. None if one is invalid.
    fn eval_point(
        &self,
        st: &State,
        j: usize,
        jac: &mut Vec<ResJac>,
        jint: &mut Vec<f64>,
        costs: Option<&mut [f64]>,
    ) -> Option<()> {
        let s = self.setup;
        let (lo, hi) = (s.pt_ptr[j], s.pt_ptr[j + 1]);
        jac.clear();
        jac.resize(hi - lo, ResJac::default());
        jint.clear();
        jint.resize((hi - lo) * 2 * s.nint, 0.0);
        self.eval_point_into(st, j, jac, jint, costs)
    }

    /// [`Self::eval_point`] into slices of the point's length (`jint` zero past each block's
    /// own columns on entry).
    fn eval_point_into(
        &self,
        st: &State,
        j: usize,
        jac: &mut [ResJac],
        jint: &mut [f64],
        mut costs: Option<&mut [f64]>,
    ) -> Option<()> {
        let s = self.setup;
        let stride = 2 * s.nint;
        let (lo, hi) = (s.pt_ptr[j], s.pt_ptr[j + 1]);
        for (x, k) in (lo..hi).enumerate() {
            let r = s.res(self.obs, k);
            let c =
                self.eval_residual(st, &r, &mut jac[x], &mut jint[x * stride..(x + 1) * stride])?;
            if let Some(costs) = costs.as_deref_mut() {
                costs[x] = c;
            }
        }
        Some(())
    }

    /// The Jacobians of point `j`'s residual blocks at `st`, the last linearisation point: from
    /// the cache when there is one, else evaluated into `jac` / `jint`.
    fn point_jacobians<'b>(
        &'b self,
        st: &State,
        j: usize,
        jac: &'b mut Vec<ResJac>,
        jint: &'b mut Vec<f64>,
    ) -> Option<(&'b [ResJac], &'b [f64])> {
        let s = self.setup;
        if let Some(c) = &self.jac_cache {
            let (lo, hi) = (s.pt_ptr[j], s.pt_ptr[j + 1]);
            let stride = 2 * s.nint;
            return Some((&c.jac[lo..hi], &c.jint[lo * stride..hi * stride]));
        }
        self.eval_point(st, j, jac, jint, None)?;
        Some((&jac[..], &jint[..]))
    }

    /// Linearises at `state`: the cost, the gradient Jᵀr and diag(JᵀJ) on both sides, and the
    /// undamped point blocks V, accumulated point by point from Jacobians evaluated on the fly.
    /// Returns the cost, or None if a residual is invalid.
    fn linearize(&mut self, st: &State) -> Option<f64> {
        let s = self.setup;
        let cl = s.chunk_len();
        let nc = s.nc;
        let stride = 2 * s.nint;
        // ½ρ per residual block, summed afterwards in fixed blocks of RES_CHUNK residuals (the
        // same order as `cost`): 8 bytes per residual, alive during this pass only.
        let mut costs = vec![0.0f64; s.num_res()];
        let mut pdata = std::mem::take(&mut self.pdata);
        let mut cache = self.jac_cache.take();
        let this = &*self;
        let cost_chunks = split_per_chunk(s, &mut costs, 1);
        // The cache is cut like the costs: each chunk writes its own points' residual blocks.
        let cache_chunks: Vec<Option<(&mut [ResJac], &mut [f64])>> = match cache.as_mut() {
            Some(c) => split_per_chunk(s, &mut c.jac, 1)
                .into_iter()
                .zip(split_per_chunk(s, &mut c.jint, stride))
                .map(Some)
                .collect(),
            None => cost_chunks.iter().map(|_| None).collect(),
        };
        let parts: Vec<Option<(Vec<f64>, Vec<f64>)>> = pdata
            .par_chunks_mut(cl)
            .zip(cost_chunks.into_par_iter())
            .zip(cache_chunks.into_par_iter())
            .enumerate()
            .map(|(ci, ((pd, cc), mut cch))| {
                let mut g = vec![0.0; nc];
                let mut d = vec![0.0; nc];
                let mut jac: Vec<ResJac> = Vec::with_capacity(32);
                let mut jint: Vec<f64> = Vec::with_capacity(32 * stride);
                let base = s.pt_ptr[ci * cl];
                for (jj, p) in pd.iter_mut().enumerate() {
                    let j = ci * cl + jj;
                    let (lo, hi) = (s.pt_ptr[j], s.pt_ptr[j + 1]);
                    let point_costs = Some(&mut cc[lo - base..hi - base]);
                    let (jac, jint): (&[ResJac], &[f64]) = match cch.as_mut() {
                        Some((cj, cji)) => {
                            let jp = &mut cj[lo - base..hi - base];
                            let ip = &mut cji[(lo - base) * stride..(hi - base) * stride];
                            this.eval_point_into(st, j, jp, ip, point_costs)?;
                            (jp, ip)
                        }
                        None => {
                            this.eval_point(st, j, &mut jac, &mut jint, point_costs)?;
                            (&jac, &jint)
                        }
                    };
                    let mut v = [[0.0; 3]; 3];
                    let mut gp = [0.0; 3];
                    for (x, k) in (lo..hi).enumerate() {
                        let r = s.res(this.obs, k);
                        let jk = &jac[x];
                        for a in 0..3 {
                            gp[a] += jk.jpt[a][0] * jk.r[0] + jk.jpt[a][1] * jk.r[1];
                            for b in 0..3 {
                                v[a][b] +=
                                    jk.jpt[a][0] * jk.jpt[b][0] + jk.jpt[a][1] * jk.jpt[b][1];
                            }
                        }
                        if r.pose_block != NONE {
                            let off = s.blocks[r.pose_block as usize].offset;
                            for c in 0..6 {
                                let col = jk.jpose[c];
                                g[off + c] += col[0] * jk.r[0] + col[1] * jk.r[1];
                                d[off + c] += col[0] * col[0] + col[1] * col[1];
                            }
                        }
                        if r.int_block != NONE {
                            let bl = s.blocks[r.int_block as usize];
                            let ji = &jint[x * stride..];
                            for c in 0..bl.size {
                                let (x0, x1) = (ji[2 * c], ji[2 * c + 1]);
                                g[bl.offset + c] += x0 * jk.r[0] + x1 * jk.r[1];
                                d[bl.offset + c] += x0 * x0 + x1 * x1;
                            }
                        }
                    }
                    p.v = v;
                    p.gp = gp;
                }
                Some((g, d))
            })
            .collect();
        self.pdata = pdata;
        self.jac_cache = cache;
        let parts: Vec<(Vec<f64>, Vec<f64>)> = parts.into_iter().collect::<Option<_>>()?;
        self.gc.iter_mut().for_each(|x| *x = 0.0);
        self.diag_c.iter_mut().for_each(|x| *x = 0.0);
        for (g, d) in parts {
            for i in 0..nc {
                self.gc[i] += g[i];
                self.diag_c[i] += d[i];
            }
        }
        for &m in &s.masked {
            self.gc[m] = 0.0;
            self.diag_c[m] = 0.0;
        }
        let partial: Vec<f64> = costs
            .par_chunks(RES_CHUNK)
            .map(|c| c.iter().fold(0.0, |a, &x| a + x))
            .collect();
        Some(partial.into_iter().fold(0.0, |a, x| a + x))
    }

    fn set_jacobi_scaling(&mut self, enabled: bool) {
        let f = |d: f64| if enabled { 1.0 / (1.0 + d.sqrt()) } else { 1.0 };
        for i in 0..self.setup.nc {
            let sc = f(self.diag_c[i]);
            self.scale_c[i] = sc * sc;
        }
        for (j, p) in self.pdata.iter().enumerate() {
            for a in 0..3 {
                let sc = f(p.v[a][a]);
                self.scale_p[j][a] = sc * sc;
            }
        }
    }

    fn gradient_max_norm(&self) -> f64 {
        let mut m = self.gc.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for (j, p) in self.pdata.iter().enumerate() {
            if self.setup.pt_var[j] != NONE {
                for a in 0..3 {
                    m = m.max(p.gp[a].abs());
                }
            }
        }
        m
    }

    /// LM damping added to diagonal entry with JᵀJ value `h` and squared Jacobi scale `sc2`:
    /// clamp(sc²·h)/sc²/radius, i.e. Ceres' D²/radius expressed in unscaled variables.
    #[inline]
    fn damping(h: f64, sc2: f64, radius: f64, min_d: f64, max_d: f64) -> f64 {
        (sc2 * h).clamp(min_d, max_d) / sc2 / radius
    }

    /// Solves the damped normal equations by Schur elimination. Returns the step (camera side
    /// then variable point slots) and the model cost decrease, or None on a numerical failure.
    fn solve_step(
        &mut self,
        st: &State,
        radius: f64,
        opts: &super::problem::SolverOptions,
    ) -> Option<(Vec<f64>, f64)> {
        let s = self.setup;
        let nc = s.nc;
        let nv = s.pattern.num_values;
        let cl = s.chunk_len();
        let (min_d, max_d) = (opts.min_lm_diagonal, opts.max_lm_diagonal);
        let stride = 2 * s.nint;
        let t_schur = Instant::now();
        let mut pdata = std::mem::take(&mut self.pdata);
        let this = &*self;
        let scale_p = &this.scale_p;

        // 1. Eliminate points chunk by chunk (each point's Jacobians evaluated on the fly).
        let parts: Vec<Option<(Vec<f64>, Vec<f64>)>> = pdata
            .par_chunks_mut(cl)
            .enumerate()
            .map(|(ci, pd)| {
                let mut sv = vec![0.0; nv];
                let mut rhs = vec![0.0; nc];
                let mut jac: Vec<ResJac> = Vec::with_capacity(32);
                let mut jint: Vec<f64> = Vec::with_capacity(32 * stride);
                // Per point: distinct blocks and their W = Σ Jbᵀ Jp (size × 3, row-major).
                // Ids and values apart: the id search stays in one cache line.
                let mut wb_ids: Vec<u32> = Vec::with_capacity(32);
                let mut wb_vals: Vec<[[f64; 3]; 16]> = Vec::with_capacity(32);
                let mut order: Vec<usize> = Vec::with_capacity(32);
                let mut z: Vec<[[f64; 3]; 16]> = Vec::with_capacity(32);
                // W_b transposed (3 × size), in sorted block order: the pair kernel's rows.
                let mut wt: Vec<[[f64; 16]; 3]> = Vec::with_capacity(32);
                // Slot of each camera-side block in wb_ids for the current point (NONE if absent).
                let mut slot: Vec<u32> = vec![NONE; s.blocks.len()];
                for &jj in &s.elim_order[ci * cl..ci * cl + pd.len()] {
                    let jj = jj as usize;
                    let p = &mut pd[jj];
                    let j = ci * cl + jj;
                    let var = s.pt_var[j] != NONE;
                    for &b in &wb_ids {
                        slot[b as usize] = NONE;
                    }
                    wb_ids.clear();
                    wb_vals.clear();
                    let (jac, jint) = this.point_jacobians(st, j, &mut jac, &mut jint)?;
                    let lo = s.pt_ptr[j];
                    for k in lo..s.pt_ptr[j + 1] {
                        let r = &s.res(this.obs, k);
                        let jk = &jac[k - lo];
                        let ji = &jint[(k - lo) * stride..(k - lo + 1) * stride];
                        let pb = r.pose_block;
                        let ib = r.int_block;
                        if pb != NONE {
                            let off = s.pattern.offset(pb, pb);
                            let o = s.blocks[pb as usize].offset;
                            for a in 0..6 {
                                let ca = jk.jpose[a];
                                rhs[o + a] -= ca[0] * jk.r[0] + ca[1] * jk.r[1];
                                for b in 0..6 {
                                    let cb = jk.jpose[b];
                                    sv[off + a * 6 + b] += ca[0] * cb[0] + ca[1] * cb[1];
                                }
                            }
                        }
                        if ib != NONE {
                            let bl = s.blocks[ib as usize];
                            let n = bl.size;
                            let off = s.pattern.offset(ib, ib);
                            for a in 0..n {
                                let (a0, a1) = (ji[2 * a], ji[2 * a + 1]);
                                rhs[bl.offset + a] -= a0 * jk.r[0] + a1 * jk.r[1];
                                for b in 0..n {
                                    sv[off + a * n + b] += a0 * ji[2 * b] + a1 * ji[2 * b + 1];
                                }
                            }
                        }
                        if pb != NONE && ib != NONE {
                            let n = s.blocks[ib as usize].size;
                            if ib > pb {
                                // block (ib, pb): rows intrinsics, cols pose
                                let off = s.pattern.offset(ib, pb);
                                for a in 0..n {
                                    for b in 0..6 {
                                        sv[off + a * 6 + b] += ji[2 * a] * jk.jpose[b][0]
                                            + ji[2 * a + 1] * jk.jpose[b][1];
                                    }
                                }
                            } else {
                                let off = s.pattern.offset(pb, ib);
                                for a in 0..6 {
                                    for b in 0..n {
                                        sv[off + a * n + b] += jk.jpose[a][0] * ji[2 * b]
                                            + jk.jpose[a][1] * ji[2 * b + 1];
                                    }
                                }
                            }
                        }
                        if !var {
                            continue;
                        }
                        for (blk, is_pose) in [(pb, true), (ib, false)] {
                            if blk == NONE {
                                continue;
                            }
                            let pos = match slot[blk as usize] {
                                NONE => {
                                    slot[blk as usize] = wb_ids.len() as u32;
                                    wb_ids.push(blk);
                                    wb_vals.push([[0.0; 3]; 16]);
                                    wb_ids.len() - 1
                                }
                                x => x as usize,
                            };
                            let w = &mut wb_vals[pos];
                            if is_pose {
                                for a in 0..6 {
                                    for c in 0..3 {
                                        w[a][c] += jk.jpose[a][0] * jk.jpt[c][0]
                                            + jk.jpose[a][1] * jk.jpt[c][1];
                                    }
                                }
                            } else {
                                for a in 0..s.blocks[blk as usize].size {
                                    for c in 0..3 {
                                        w[a][c] +=
                                            ji[2 * a] * jk.jpt[c][0] + ji[2 * a + 1] * jk.jpt[c][1];
                                    }
                                }
                            }
                        }
                    }
                    if !var {
                        continue;
                    }
                    let mut vm = Matrix3::from_fn(|a, b| p.v[a][b]);
                    for a in 0..3 {
                        vm[(a, a)] += Self::damping(p.v[a][a], scale_p[j][a], radius, min_d, max_d);
                    }
                    let vinv = vm.cholesky()?.inverse();
                    if !vinv.iter().all(|x| x.is_finite()) {
                        return None;
                    }
                    for a in 0..3 {
                        for b in 0..3 {
                            p.vinv[a][b] = vinv[(a, b)];
                        }
                    }
                    order.clear();
                    order.extend(0..wb_ids.len());
                    order.sort_unstable_by_key(|&x| wb_ids[x]);
                    // Z_a = W_a V⁻¹; S_ab −= Z_a W_bᵀ (a ≥ b); rhs_a += Z_a g_p.
                    z.clear();
                    wt.clear();
                    for &x in order.iter() {
                        let blk = wb_ids[x];
                        let w = &wb_vals[x];
                        let n = s.blocks[blk as usize].size;
                        let mut za = [[0.0; 3]; 16];
                        let mut wtb = [[0.0; 16]; 3];
                        for a in 0..n {
                            for c in 0..3 {
                                za[a][c] = w[a][0] * vinv[(0, c)]
                                    + w[a][1] * vinv[(1, c)]
                                    + w[a][2] * vinv[(2, c)];
                                wtb[c][a] = w[a][c];
                            }
                        }
                        let o = s.blocks[blk as usize].offset;
                        for a in 0..n {
                            rhs[o + a] +=
                                za[a][0] * p.gp[0] + za[a][1] * p.gp[1] + za[a][2] * p.gp[2];
                        }
                        z.push(za);
                        wt.push(wtb);
                    }
                    subtract_pairs(s, &wb_ids, &order, &z, &wt, &mut sv);
                }
                Some((sv, rhs))
            })
            .collect();
        self.pdata = pdata;
        let mut parts: Vec<(Vec<f64>, Vec<f64>)> = parts.into_iter().collect::<Option<Vec<_>>>()?;
        let (mut sv, mut rhs) = parts.swap_remove(0);
        // swap_remove moved the last chunk to 0; keep a fixed summation order regardless.
        {
            let rest = &parts;
            sv.par_chunks_mut(1 << 14)
                .enumerate()
                .for_each(|(ci, dst)| {
                    let base = ci << 14;
                    for p in rest {
                        for (i, d) in dst.iter_mut().enumerate() {
                            *d += p.0[base + i];
                        }
                    }
                });
            for p in rest {
                for i in 0..nc {
                    rhs[i] += p.1[i];
                }
            }
        }
        // 2. Camera-side damping; gauge-fixed coordinates become identity rows.
        for (b, bl) in s.blocks.iter().enumerate() {
            let off = s.pattern.offset(b as u32, b as u32);
            for a in 0..bl.size {
                let i = bl.offset + a;
                sv[off + a * bl.size + a] +=
                    Self::damping(self.diag_c[i], self.scale_c[i], radius, min_d, max_d);
            }
        }
        for &m in &s.masked {
            let (b, a) = s.block_of(m);
            let bl = s.blocks[b];
            let off = s.pattern.offset(b as u32, b as u32);
            sv[off + a * bl.size + a] = 1.0;
            rhs[m] = 0.0;
        }
        // 3. Reduced camera system.
        let t_factor = Instant::now();
        self.t_schur += t_schur.elapsed().as_secs_f64();
        let mut dc = rhs;
        if nc > 0 {
            match &s.factor {
                Factor::Dense => {
                    let m = &mut self.dense;
                    for (b, col) in s.pattern.cols.iter().enumerate() {
                        let bb = s.blocks[b];
                        for &(a, off) in col {
                            let ba = s.blocks[a as usize];
                            for r in 0..ba.size {
                                for q in 0..bb.size {
                                    m[(ba.offset + r, bb.offset + q)] = sv[off + r * bb.size + q];
                                }
                            }
                        }
                    }
                    let llt = m.as_ref().llt(Side::Lower).ok()?;
                    llt.solve_in_place(MatMut::from_column_major_slice_mut(&mut dc, nc, 1));
                }
                Factor::Sparse {
                    pattern,
                    src,
                    symbolic,
                } => {
                    let vals: Vec<f64> = src.par_iter().map(|&i| sv[i]).collect();
                    let a = SparseColMatRef::new(pattern.as_ref(), &vals);
                    // The numeric factorisation and the solve run sequentially: faer's
                    // parallel supernodal kernels split the work by the pool's thread count,
                    // which changed the result's bits between 1 and 2 threads.
                    let par = faer::Par::Seq;
                    let req = symbolic
                        .factorize_numeric_llt_scratch::<f64>(par, Default::default())
                        .or(symbolic.solve_in_place_scratch::<f64>(1, par));
                    let mut mem = MemBuffer::try_new(req).ok()?;
                    let stack = MemStack::new(&mut mem);
                    let mut lvals = vec![0.0f64; symbolic.len_val()];
                    let llt = symbolic
                        .factorize_numeric_llt::<f64>(
                            &mut lvals,
                            a,
                            Side::Lower,
                            Default::default(),
                            par,
                            stack,
                            Default::default(),
                        )
                        .ok()?;
                    llt.solve_in_place_with_conj(
                        faer::Conj::No,
                        MatMut::from_column_major_slice_mut(&mut dc, nc, 1),
                        par,
                        stack,
                    );
                }
            }
            if !dc.iter().all(|x| x.is_finite()) {
                return None;
            }
        }
        self.t_factor += t_factor.elapsed().as_secs_f64();
        let t_back = Instant::now();
        // 4. Back-substitute points and accumulate the model decrease −(Jδ)·r − ½|Jδ|².
        let mut dp = vec![0.0; 3 * s.n_var_pts];
        let dc_ref = &dc;
        let this = &*self;
        let pdata = &self.pdata;
        let partial: Vec<Option<(usize, Vec<f64>, f64)>> = (0..s.num_chunks())
            .into_par_iter()
            .map(|ci| {
                let lo = (ci * cl).min(s.pts.len());
                let hi = ((ci + 1) * cl).min(s.pts.len());
                let mut out = Vec::new();
                let mut model = 0.0;
                let mut jac: Vec<ResJac> = Vec::with_capacity(32);
                let mut jint: Vec<f64> = Vec::with_capacity(32 * stride);
                for j in lo..hi {
                    let mut jc: Vec<[f64; 2]> = Vec::new();
                    let mut t = [0.0; 3];
                    let (jac, jint) = this.point_jacobians(st, j, &mut jac, &mut jint)?;
                    let k0 = s.pt_ptr[j];
                    for k in k0..s.pt_ptr[j + 1] {
                        let x = k - k0;
                        let v = Self::camera_jdelta(
                            s,
                            &jac[x],
                            &jint[x * stride..(x + 1) * stride],
                            &s.res(this.obs, k),
                            dc_ref,
                        );
                        jc.push(v);
                        for a in 0..3 {
                            t[a] += jac[x].jpt[a][0] * v[0] + jac[x].jpt[a][1] * v[1];
                        }
                    }
                    let mut d = [0.0; 3];
                    if s.pt_var[j] != NONE {
                        let p = &pdata[j];
                        for a in 0..3 {
                            t[a] += p.gp[a];
                        }
                        for a in 0..3 {
                            d[a] =
                                -(p.vinv[a][0] * t[0] + p.vinv[a][1] * t[1] + p.vinv[a][2] * t[2]);
                        }
                        out.extend_from_slice(&d);
                    }
                    for x in 0..s.pt_ptr[j + 1] - k0 {
                        let jk = &jac[x];
                        let mut v = jc[x];
                        for a in 0..3 {
                            v[0] += jk.jpt[a][0] * d[a];
                            v[1] += jk.jpt[a][1] * d[a];
                        }
                        model -=
                            v[0] * jk.r[0] + v[1] * jk.r[1] + 0.5 * (v[0] * v[0] + v[1] * v[1]);
                    }
                }
                Some((lo, out, model))
            })
            .collect();
        let partial: Vec<(usize, Vec<f64>, f64)> = partial.into_iter().collect::<Option<_>>()?;
        let mut model = 0.0;
        let mut w = 0;
        for (_, out, m) in partial {
            dp[w..w + out.len()].copy_from_slice(&out);
            w += out.len();
            model += m;
        }
        let mut delta = dc;
        delta.extend_from_slice(&dp);
        self.t_schur += t_back.elapsed().as_secs_f64();
        Some((delta, model))
    }

    #[inline]
    fn camera_jdelta(s: &Setup, jk: &ResJac, ji: &[f64], r: &Res, dc: &[f64]) -> [f64; 2] {
        let mut v = [0.0; 2];
        if r.pose_block != NONE {
            let o = s.blocks[r.pose_block as usize].offset;
            for c in 0..6 {
                v[0] += jk.jpose[c][0] * dc[o + c];
                v[1] += jk.jpose[c][1] * dc[o + c];
            }
        }
        if r.int_block != NONE {
            let bl = s.blocks[r.int_block as usize];
            for c in 0..bl.size {
                v[0] += ji[2 * c] * dc[bl.offset + c];
                v[1] += ji[2 * c + 1] * dc[bl.offset + c];
            }
        }
        v
    }
}

/// S_ab −= Z_a W_bᵀ for every pair a ≥ b of one point's camera-side blocks (`order` sorts
/// `ids`; `z` and `wt` are in that sorted order). Column by column, each column's destination
/// offsets found by one forward walk through the pattern's sorted rows (no search per pair).
/// Each destination entry gets exactly one term per point, so the visiting order does not change
/// any result.
fn subtract_pairs(
    s: &Setup,
    ids: &[u32],
    order: &[usize],
    z: &[[[f64; 3]; 16]],
    wt: &[[[f64; 16]; 3]],
    sv: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { subtract_pairs_avx2(s, ids, order, z, wt, sv) };
            return;
        }
    }
    subtract_pairs_body(s, ids, order, z, wt, sv);
}

/// [`subtract_pairs_body`] compiled for AVX2: separate multiplies and adds (no FMA contraction
/// in Rust), so the same bits as the baseline build.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2")]
unsafe fn subtract_pairs_avx2(
    s: &Setup,
    ids: &[u32],
    order: &[usize],
    z: &[[[f64; 3]; 16]],
    wt: &[[[f64; 16]; 3]],
    sv: &mut [f64],
) {
    subtract_pairs_body(s, ids, order, z, wt, sv);
}

#[inline(always)]
fn subtract_pairs_body(
    s: &Setup,
    ids: &[u32],
    order: &[usize],
    z: &[[[f64; 3]; 16]],
    wt: &[[[f64; 16]; 3]],
    sv: &mut [f64],
) {
    for y in 0..order.len() {
        let bb = ids[order[y]];
        let nb = s.blocks[bb as usize].size;
        let col = &s.pattern.cols[bb as usize];
        let wb = &wt[y];
        let mut pos = 0usize;
        for x in y..order.len() {
            let ba = ids[order[x]];
            while col[pos].0 < ba {
                pos += 1;
            }
            debug_assert_eq!(col[pos].0, ba);
            let off = col[pos].1;
            let na = s.blocks[ba as usize].size;
            let za = &z[x];
            match (na, nb) {
                (6, 6) => pair_kernel::<6, 6>(za, wb, &mut sv[off..off + 36]),
                (3, 6) => pair_kernel::<3, 6>(za, wb, &mut sv[off..off + 18]),
                (6, 3) => pair_kernel::<6, 3>(za, wb, &mut sv[off..off + 18]),
                (3, 3) => pair_kernel::<3, 3>(za, wb, &mut sv[off..off + 9]),
                _ => {
                    for a in 0..na {
                        let row = &mut sv[off + a * nb..off + (a + 1) * nb];
                        for (b, dst) in row.iter_mut().enumerate() {
                            *dst -= za[a][0] * wb[0][b] + za[a][1] * wb[1][b] + za[a][2] * wb[2][b];
                        }
                    }
                }
            }
        }
    }
}

/// dst (NA × NB, row-major) −= Z Wᵀ with Z = `za` (NA × 3) and Wᵀ = `wt` (3 × NB).
#[inline(always)]
fn pair_kernel<const NA: usize, const NB: usize>(
    za: &[[f64; 3]; 16],
    wt: &[[f64; 16]; 3],
    dst: &mut [f64],
) {
    let dst: &mut [f64] = &mut dst[..NA * NB];
    for a in 0..NA {
        let zr = za[a];
        for b in 0..NB {
            dst[a * NB + b] -= zr[0] * wt[0][b] + zr[1] * wt[1][b] + zr[2] * wt[2][b];
        }
    }
}

impl Setup {
    fn factor_is_dense(&self) -> bool {
        matches!(self.factor, Factor::Dense)
    }

    fn block_of(&self, i: usize) -> (usize, usize) {
        let b = self.blocks.partition_point(|bl| bl.offset <= i) - 1;
        (b, i - self.blocks[b].offset)
    }

    /// x ⊞ δ.
    fn apply(&self, st: &State, delta: &[f64]) -> State {
        let mut out = st.clone();
        for (i, &b) in self.image_block.iter().enumerate() {
            if b == NONE {
                continue;
            }
            let o = self.blocks[b as usize].offset;
            let dr = Vector3::new(delta[o], delta[o + 1], delta[o + 2]);
            let dt = Vector3::new(delta[o + 3], delta[o + 4], delta[o + 5]);
            let pose = &mut out.poses[i];
            pose.rotation = UnitQuaternion::from_scaled_axis(dr) * pose.rotation;
            pose.translation += dt;
        }
        for (c, &b) in self.camera_block.iter().enumerate() {
            if b == NONE {
                continue;
            }
            let o = self.blocks[b as usize].offset;
            for (x, &pi) in self.camera_int[c].iter().enumerate() {
                out.cameras[c].params[pi] += delta[o + x];
            }
        }
        for (j, &v) in self.pt_var.iter().enumerate() {
            if v == NONE {
                continue;
            }
            let o = self.nc + 3 * v as usize;
            out.points[self.pts[j] as usize] += Vector3::new(delta[o], delta[o + 1], delta[o + 2]);
        }
        out
    }

    /// Norm of the variable parameters in their ambient representation (quaternion, translation,
    /// intrinsics, points), for the parameter tolerance.
    fn x_norm(&self, st: &State) -> f64 {
        let mut n = 0.0;
        for (i, &b) in self.image_block.iter().enumerate() {
            if b != NONE {
                n += 1.0 + st.poses[i].translation.norm_squared();
            }
        }
        for (c, &b) in self.camera_block.iter().enumerate() {
            if b != NONE {
                n += self.camera_int[c]
                    .iter()
                    .map(|&i| st.cameras[c].params[i].powi(2))
                    .sum::<f64>();
            }
        }
        for (j, &v) in self.pt_var.iter().enumerate() {
            if v != NONE {
                n += st.points[self.pts[j] as usize].norm_squared();
            }
        }
        n.sqrt()
    }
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
    let mut summary = BaSummary {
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
    };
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
    let mut radius = opts.initial_trust_region_radius;
    let mut decrease_factor = 2.0;
    let mut invalid = 0usize;
    let termination = loop {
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
        let step = solver.solve_step(&state, radius, opts);
        let reject = |radius: &mut f64, decrease_factor: &mut f64| {
            *radius /= *decrease_factor;
            *decrease_factor *= 2.0;
        };
        let Some((delta, model_change)) = step.filter(|(_, m)| m.is_finite() && *m > 0.0) else {
            invalid += 1;
            summary.unsuccessful_steps += 1;
            if invalid > opts.max_num_consecutive_invalid_steps {
                break Termination::TooManyInvalidSteps;
            }
            reject(&mut radius, &mut decrease_factor);
            continue;
        };
        let step_norm = delta.iter().map(|x| x * x).sum::<f64>().sqrt();
        let x_norm = setup.x_norm(&state);
        if step_norm <= opts.parameter_tolerance * (x_norm + opts.parameter_tolerance) {
            summary.unsuccessful_steps += 1;
            break Termination::ParameterTolerance;
        }
        let candidate = setup.apply(&state, &delta);
        let t_eval = Instant::now();
        let new_cost = solver.cost(&candidate);
        solver.t_eval += t_eval.elapsed().as_secs_f64();
        let Some(new_cost) = new_cost else {
            invalid += 1;
            summary.unsuccessful_steps += 1;
            if invalid > opts.max_num_consecutive_invalid_steps {
                break Termination::TooManyInvalidSteps;
            }
            reject(&mut radius, &mut decrease_factor);
            continue;
        };
        invalid = 0;
        let change = cost - new_cost;
        if change.abs() <= opts.function_tolerance * cost {
            if change > 0.0 {
                state = candidate;
                cost = new_cost;
                summary.successful_steps += 1;
            } else {
                summary.unsuccessful_steps += 1;
            }
            break Termination::FunctionTolerance;
        }
        let rho = change / model_change;
        if rho > opts.min_relative_decrease {
            state = candidate;
            summary.successful_steps += 1;
            let t_eval = Instant::now();
            let lin = solver.linearize(&state);
            solver.t_eval += t_eval.elapsed().as_secs_f64();
            match lin {
                Some(c) => cost = c,
                None => {
                    // cost() accepted the point, so this only happens if a Jacobian is not finite.
                    cost = new_cost;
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
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle_adjustment::synthetic::{generate, SyntheticSpec};
    use endosfm_geometry::CameraModelId;

    /// Raw residuals (trivial loss) of every residual block at `st`.
    fn residuals(s: &Setup, obs: &[BaObservation], st: &State) -> Vec<f64> {
        let mut out = Vec::new();
        for r in (0..s.num_res()).map(|k| s.res(obs, k)) {
            let img = &st.poses[r.image as usize];
            let p = img.transform_point(&st.points[r.point as usize]);
            let uv = st.cameras[r.camera as usize].project(&p).unwrap();
            out.push(uv.x - r.uv.x);
            out.push(uv.y - r.uv.y);
        }
        out
    }

    fn state_of(p: &BaProblem) -> State {
        State {
            poses: p.images.iter().map(|i| i.cam_from_world).collect(),
            points: p.points.clone(),
            cameras: p.cameras.clone(),
        }
    }

    /// Dense Jacobian (rows: residuals; columns: camera side then point slots) and the
    /// (robust-corrected) residual vector at `st`, from the solver's per-point evaluation.
    fn dense_jacobian(solver: &Solver, s: &Setup, st: &State) -> (Vec<Vec<f64>>, Vec<f64>) {
        let n = s.nc + 3 * s.n_var_pts;
        let mut rows = vec![vec![0.0; n]; 2 * s.num_res()];
        let mut resid = vec![0.0; 2 * s.num_res()];
        let (mut jac, mut jint) = (Vec::new(), Vec::new());
        for (j, w) in s.pt_ptr.windows(2).enumerate() {
            solver.eval_point(st, j, &mut jac, &mut jint, None).unwrap();
            for k in w[0]..w[1] {
                let r = &s.res(solver.obs, k);
                let jk = &jac[k - w[0]];
                resid[2 * k] = jk.r[0];
                resid[2 * k + 1] = jk.r[1];
                for d in 0..2 {
                    let row = &mut rows[2 * k + d];
                    if r.pose_block != NONE {
                        let o = s.blocks[r.pose_block as usize].offset;
                        for c in 0..6 {
                            row[o + c] = jk.jpose[c][d];
                        }
                    }
                    if r.int_block != NONE {
                        let bl = s.blocks[r.int_block as usize];
                        let ji = &jint[(k - w[0]) * 2 * s.nint..];
                        for c in 0..bl.size {
                            row[bl.offset + c] = ji[2 * c + d];
                        }
                    }
                    if s.pt_var[j] != NONE {
                        let o = s.nc + 3 * s.pt_var[j] as usize;
                        for c in 0..3 {
                            row[o + c] = jk.jpt[c][d];
                        }
                    }
                }
            }
        }
        (rows, resid)
    }

    #[test]
    fn jacobian_matches_finite_differences_for_every_model() {
        let models = [
            CameraModelId::SimplePinhole,
            CameraModelId::Pinhole,
            CameraModelId::SimpleRadial,
            CameraModelId::Radial,
            CameraModelId::OpenCv,
            CameraModelId::OpenCvFisheye,
            CameraModelId::FullOpenCv,
        ];
        for model in models {
            let spec = SyntheticSpec {
                num_images: 4,
                num_points: 12,
                min_obs: 2,
                max_obs: 4,
                model,
                shared_camera: false,
                seed: 3,
                ..Default::default()
            };
            let problem = generate(&spec).initial;
            let options = BaOptions {
                refine_principal_point: true,
                gauge: Gauge::Unfixed,
                ..Default::default()
            };
            let sel = BaSelection::global(&problem);
            let setup = Setup::new(&problem, &sel, &options).unwrap();
            let st = state_of(&problem);
            let mut solver = Solver::new(&setup, &problem.observations, LossFunction::Trivial, 0);
            solver.linearize(&st).unwrap();
            let (jac, _) = dense_jacobian(&solver, &setup, &st);
            let n = setup.nc + 3 * setup.n_var_pts;
            assert_eq!(n, 4 * (6 + model.num_params()) + 36);
            let mut worst = 0.0f64;
            for col in 0..n {
                let mut d = vec![0.0; n];
                let h = 1e-6;
                d[col] = h;
                let rp = residuals(&setup, &problem.observations, &setup.apply(&st, &d));
                d[col] = -h;
                let rm = residuals(&setup, &problem.observations, &setup.apply(&st, &d));
                for row in 0..rp.len() {
                    let fd = (rp[row] - rm[row]) / (2.0 * h);
                    let an = jac[row][col];
                    let err = (fd - an).abs() / (1.0 + fd.abs().max(an.abs()));
                    worst = worst.max(err);
                    assert!(
                        err < 1e-5,
                        "{model}: column {col} row {row}: analytic {an} vs numeric {fd}"
                    );
                }
            }
            assert!(worst < 1e-5);
        }
    }

    #[test]
    fn robust_gradient_matches_finite_difference_of_cost() {
        let spec = SyntheticSpec {
            num_images: 5,
            num_points: 30,
            min_obs: 2,
            max_obs: 5,
            outlier_fraction: 0.2,
            perturbation: 0.3,
            seed: 5,
            ..Default::default()
        };
        let problem = generate(&spec).initial;
        for loss in [
            LossFunction::Huber { scale: 2.0 },
            LossFunction::SoftL1 { scale: 1.5 },
            LossFunction::Cauchy { scale: 3.0 },
        ] {
            let options = BaOptions {
                gauge: Gauge::TwoImages,
                loss,
                ..Default::default()
            };
            let sel = BaSelection::global(&problem);
            let setup = Setup::new(&problem, &sel, &options).unwrap();
            assert_eq!(setup.masked.len(), 1, "scale coordinate fixed");
            let st = state_of(&problem);
            let mut solver = Solver::new(&setup, &problem.observations, loss, 0);
            let cost = solver.linearize(&st).unwrap();
            assert!((cost - problem.cost(loss).0).abs() < 1e-9 * cost);
            let mut grad = solver.gc.clone();
            for (j, p) in solver.pdata.iter().enumerate() {
                if setup.pt_var[j] != NONE {
                    grad.extend_from_slice(&p.gp);
                }
            }
            let n = grad.len();
            for col in 0..n {
                let mut d = vec![0.0; n];
                let h = 1e-6;
                d[col] = h;
                let cp = solver.cost(&setup.apply(&st, &d)).unwrap();
                d[col] = -h;
                let cm = solver.cost(&setup.apply(&st, &d)).unwrap();
                let fd = (cp - cm) / (2.0 * h);
                let expected = if setup.masked.contains(&col) { 0.0 } else { fd };
                assert!(
                    (grad[col] - expected).abs() < 1e-4 * (1.0 + fd.abs()),
                    "{loss:?} column {col}: analytic {} vs numeric {fd}",
                    grad[col]
                );
            }
        }
    }

    /// The passes that evaluate Jacobians on the fly (linearisation: gradient, JᵀJ diagonal, V;
    /// Schur elimination and back-substitution: the LM step and its model decrease) agree with
    /// the dense damped normal equations built from the same per-residual Jacobians, on a
    /// problem with a robust loss, shared refined intrinsics, constant images, a gauge-masked
    /// coordinate and constant points; and they give bit-identical results when repeated.
    #[test]
    fn on_the_fly_jacobians_match_dense_normal_equations() {
        let spec = SyntheticSpec {
            num_images: 6,
            num_points: 40,
            min_obs: 2,
            max_obs: 5,
            outlier_fraction: 0.1,
            perturbation: 0.3,
            model: CameraModelId::SimpleRadial,
            shared_camera: true,
            seed: 11,
            ..Default::default()
        };
        let problem = generate(&spec).initial;
        let loss = LossFunction::Cauchy { scale: 2.0 };
        let options = BaOptions {
            loss,
            gauge: Gauge::TwoImages,
            ..Default::default()
        };
        let mut sel = BaSelection::global(&problem);
        sel.images[5] = BlockState::Constant;
        sel.points[3] = BlockState::Constant;
        sel.points[7] = BlockState::Constant;
        let setup = Setup::new(&problem, &sel, &options).unwrap();
        assert!(setup.nint > 0 && !setup.masked.is_empty());
        let st = state_of(&problem);
        // Both ways of getting the step's Jacobians: re-evaluated per pass, and cached.
        let mut steps = Vec::new();
        for cache_bytes in [0, usize::MAX] {
            let mut solver = Solver::new(&setup, &problem.observations, loss, cache_bytes);
            assert_eq!(solver.jac_cache.is_some(), cache_bytes > 0);
            let cost = solver.linearize(&st).unwrap();
            assert!((cost - problem.cost(loss).0).abs() < 1e-9 * cost);
            solver.set_jacobi_scaling(true);
            let (jac, r) = dense_jacobian(&solver, &setup, &st);
            let n = setup.nc + 3 * setup.n_var_pts;
            // H = JᵀJ, g = Jᵀr.
            let mut h = nalgebra::DMatrix::<f64>::zeros(n, n);
            let mut g = nalgebra::DVector::<f64>::zeros(n);
            for (row, &ri) in jac.iter().zip(&r) {
                for a in 0..n {
                    if row[a] == 0.0 {
                        continue;
                    }
                    g[a] += row[a] * ri;
                    for b in 0..n {
                        h[(a, b)] += row[a] * row[b];
                    }
                }
            }
            let tol = |x: f64| 1e-9 * (1.0 + x.abs());
            for i in 0..setup.nc {
                assert!((solver.gc[i] - g[i]).abs() < tol(g[i]), "gradient {i}");
                assert!(
                    (solver.diag_c[i] - h[(i, i)]).abs() < tol(h[(i, i)]),
                    "diag {i}"
                );
            }
            for (j, p) in solver.pdata.iter().enumerate() {
                if setup.pt_var[j] == NONE {
                    continue;
                }
                let o = setup.nc + 3 * setup.pt_var[j] as usize;
                for a in 0..3 {
                    assert!((p.gp[a] - g[o + a]).abs() < tol(g[o + a]));
                    for b in 0..3 {
                        assert!((p.v[a][b] - h[(o + a, o + b)]).abs() < tol(h[(o + a, o + b)]));
                    }
                }
            }
            // (H + D) δ = −g with the solver's damping; gauge-fixed coordinates held at 0.
            let opts = crate::bundle_adjustment::SolverOptions::default();
            let radius = 1e3;
            let mut m = h.clone();
            let mut rhs = -g.clone();
            for i in 0..setup.nc {
                m[(i, i)] += Solver::damping(
                    solver.diag_c[i],
                    solver.scale_c[i],
                    radius,
                    opts.min_lm_diagonal,
                    opts.max_lm_diagonal,
                );
            }
            for (j, p) in solver.pdata.iter().enumerate() {
                if setup.pt_var[j] == NONE {
                    continue;
                }
                let o = setup.nc + 3 * setup.pt_var[j] as usize;
                for a in 0..3 {
                    m[(o + a, o + a)] += Solver::damping(
                        p.v[a][a],
                        solver.scale_p[j][a],
                        radius,
                        opts.min_lm_diagonal,
                        opts.max_lm_diagonal,
                    );
                }
            }
            for &k in &setup.masked {
                for x in 0..n {
                    m[(k, x)] = 0.0;
                    m[(x, k)] = 0.0;
                }
                m[(k, k)] = 1.0;
                rhs[k] = 0.0;
            }
            let expected = m.cholesky().expect("positive definite").solve(&rhs);
            let (delta, model) = solver.solve_step(&st, radius, &opts).unwrap();
            assert_eq!(delta.len(), n);
            let scale = expected.amax();
            for i in 0..n {
                assert!(
                    (delta[i] - expected[i]).abs() < 1e-7 * scale,
                    "step {i}: {} vs {}",
                    delta[i],
                    expected[i]
                );
            }
            // Model decrease −(Jδ)·r − ½|Jδ|².
            let mut expected_model = 0.0;
            for (row, &ri) in jac.iter().zip(&r) {
                let jd: f64 = row.iter().zip(&expected).map(|(a, b)| a * b).sum();
                expected_model -= jd * ri + 0.5 * jd * jd;
            }
            assert!((model - expected_model).abs() < 1e-7 * expected_model.abs());
            // Repeated passes see the same Jacobians: bit-identical results.
            let (delta2, model2) = solver.solve_step(&st, radius, &opts).unwrap();
            assert_eq!(delta, delta2);
            assert_eq!(model.to_bits(), model2.to_bits());
            let gc = solver.gc.clone();
            assert_eq!(solver.linearize(&st).unwrap().to_bits(), cost.to_bits());
            assert_eq!(gc, solver.gc);
            steps.push((delta, model.to_bits()));
        }
        assert_eq!(steps[0], steps[1], "the cache changes no value");
    }

    #[test]
    fn a_solve_gives_the_same_bits_with_and_without_the_jacobian_cache() {
        let spec = SyntheticSpec {
            num_images: 12,
            num_points: 300,
            min_obs: 2,
            max_obs: 8,
            outlier_fraction: 0.05,
            perturbation: 0.5,
            model: CameraModelId::SimpleRadial,
            shared_camera: true,
            seed: 5,
            ..Default::default()
        };
        let start = generate(&spec).initial;
        let sel = BaSelection::global(&start);
        let mut results = Vec::new();
        for cache_bytes in [0, usize::MAX] {
            let mut problem = start.clone();
            let mut options = BaOptions {
                loss: LossFunction::SoftL1 { scale: 1.0 },
                ..Default::default()
            };
            options.solver.jacobian_cache_bytes = cache_bytes;
            let summary = solve(&mut problem, &sel, &options).unwrap();
            assert!(summary.successful_steps > 2, "{summary:?}");
            assert!(
                summary.final_cost < 0.2 * summary.initial_cost,
                "{summary:?}"
            );
            let bits: Vec<u64> = problem
                .points
                .iter()
                .flat_map(|p| p.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
                .chain(
                    problem
                        .cameras
                        .iter()
                        .flat_map(|c| c.params.iter().map(|x| x.to_bits())),
                )
                .collect();
            results.push((bits, summary.iterations, summary.final_cost.to_bits()));
        }
        assert_eq!(results[0], results[1]);
    }
}
