//! The fixed structure of one solve: which residual blocks take part, the gauge, the camera-side
//! parameter blocks, the points' CSR, the pattern of the reduced camera system and its
//! factorisation, and the state update x ⊞ δ.

use faer::sparse::linalg::cholesky::factorize_symbolic_cholesky;
use faer::sparse::SymbolicSparseColMat;
use faer::Side;
use nalgebra::{UnitQuaternion, Vector3};

use super::{res_of, residual_sq, Block, BlockPattern, Factor, Res, Setup, State, NONE};
use crate::bundle_adjustment::problem::{
    refined_intrinsic_indices, BaError, BaObservation, BaOptions, BaProblem, BaSelection,
    BlockState, Gauge, LinearSolverType,
};

/// Camera-side parameter blocks: variable poses first, then refined intrinsics.
struct CameraBlocks {
    blocks: Vec<Block>,
    nc: usize,
    image_block: Vec<u32>,
    camera_block: Vec<u32>,
    camera_int: Vec<Vec<usize>>,
    nint: usize,
    masked: Vec<usize>,
}

/// Participating points and their CSR into the residual order.
struct PointIndex {
    pts: Vec<u32>,
    pt_ptr: Vec<usize>,
    pt_var: Vec<u32>,
    n_var_pts: usize,
}

impl Setup {
    /// Residual block `k` (in point order); `obs` is the problem's observation list.
    #[inline]
    pub(super) fn res(&self, obs: &[BaObservation], k: usize) -> Res {
        res_of(
            &obs[self.order[k] as usize],
            &self.image_camera,
            &self.image_block,
            &self.camera_block,
        )
    }

    /// Number of residual blocks.
    pub(super) fn num_res(&self) -> usize {
        self.order.len()
    }

    pub(super) fn new(
        problem: &BaProblem,
        sel: &BaSelection,
        options: &BaOptions,
    ) -> Result<Self, BaError> {
        let image_state = effective_states(&sel.images, options.refine_poses);
        let point_state = effective_states(&sel.points, options.refine_points);
        let (order, dropped) = valid_residuals(problem, &image_state, &point_state)?;
        let n_img = problem.images.len();
        let mut img_used = vec![false; n_img];
        for &k in &order {
            img_used[problem.observations[k as usize].image] = true;
        }
        let pose_mask = gauge_mask(
            problem,
            options.gauge,
            &order,
            &image_state,
            &point_state,
            &img_used,
        );
        let cb = camera_blocks(problem, sel, options, &image_state, &img_used, &pose_mask);
        let image_camera: Vec<u32> = problem.images.iter().map(|i| i.camera as u32).collect();
        let res_at = |k: usize| {
            res_of(
                &problem.observations[order[k] as usize],
                &image_camera,
                &cb.image_block,
                &cb.camera_block,
            )
        };
        let pi = point_index(order.len(), &point_state, &res_at);
        let pattern = reduced_pattern(&cb.blocks, &pi, &res_at);
        let linear_solver = match options.solver.linear_solver {
            LinearSolverType::Auto => {
                if cb.nc <= options.solver.max_dense_camera_params {
                    LinearSolverType::DenseSchur
                } else {
                    LinearSolverType::SparseSchur
                }
            }
            other => other,
        };
        let factor = if linear_solver == LinearSolverType::SparseSchur && cb.nc > 0 {
            build_sparse(&cb.blocks, &pattern, cb.nc)?
        } else {
            Factor::Dense
        };
        let underconstrained = count_underconstrained(problem, &pi, &res_at);
        let mut setup = Self {
            order,
            image_camera,
            pts: pi.pts,
            pt_ptr: pi.pt_ptr,
            pt_var: pi.pt_var,
            elim_order: Vec::new(),
            n_var_pts: pi.n_var_pts,
            blocks: cb.blocks,
            nc: cb.nc,
            image_block: cb.image_block,
            camera_block: cb.camera_block,
            camera_int: cb.camera_int,
            pose_mask,
            masked: cb.masked,
            nint: cb.nint,
            pattern,
            factor,
            dropped,
            underconstrained,
            linear_solver,
        };
        setup.elim_order = setup.elimination_order(problem);
        Ok(setup)
    }

    /// The order in which the Schur elimination visits each chunk's points (see
    /// [`Setup::elim_order`]).
    fn elimination_order(&self, problem: &BaProblem) -> Vec<u32> {
        let cl = self.chunk_len();
        let first_image =
            |j: usize| problem.observations[self.order[self.pt_ptr[j]] as usize].image;
        let mut elim_order = Vec::with_capacity(self.pts.len());
        for lo in (0..self.pts.len()).step_by(cl) {
            let hi = (lo + cl).min(self.pts.len());
            let mut local: Vec<u32> = (0..(hi - lo) as u32).collect();
            local.sort_by_key(|&x| (first_image(lo + x as usize), x));
            elim_order.extend_from_slice(&local);
        }
        elim_order
    }

    pub(super) fn num_params(&self) -> usize {
        self.nc - self.masked.len() + 3 * self.n_var_pts
    }

    /// Number of contiguous point chunks for reductions: fixed by the problem, not the machine.
    pub(super) fn num_chunks(&self) -> usize {
        let bytes = 8 * (self.pattern.num_values + self.nc).max(1);
        (32usize << 20)
            .div_ceil(bytes)
            .clamp(2, 8)
            .min(self.pts.len().max(1))
    }

    pub(super) fn chunk_len(&self) -> usize {
        self.pts.len().div_ceil(self.num_chunks()).max(1)
    }
}

/// The symbolic sparse Cholesky of the reduced camera system's pattern.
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

impl Setup {
    pub(super) fn factor_is_dense(&self) -> bool {
        matches!(self.factor, Factor::Dense)
    }

    pub(super) fn block_of(&self, i: usize) -> (usize, usize) {
        let b = self.blocks.partition_point(|bl| bl.offset <= i) - 1;
        (b, i - self.blocks[b].offset)
    }

    /// x ⊞ δ.
    pub(super) fn apply(&self, st: &State, delta: &[f64]) -> State {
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
    pub(super) fn x_norm(&self, st: &State) -> f64 {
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

/// The selection's block states with variable blocks held constant unless `refine` is set.
fn effective_states(states: &[BlockState], refine: bool) -> Vec<BlockState> {
    let mut out = states.to_vec();
    if !refine {
        for s in out.iter_mut() {
            if *s == BlockState::Variable {
                *s = BlockState::Constant;
            }
        }
    }
    out
}

/// Residual blocks whose initial projection is valid (observation indices, sorted by point then
/// image), and the number dropped because it is not.
fn valid_residuals(
    problem: &BaProblem,
    image_state: &[BlockState],
    point_state: &[BlockState],
) -> Result<(Vec<u32>, usize), BaError> {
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
    Ok((obs_idx, dropped))
}

/// Per image, the pose coordinates the gauge holds fixed: with [`Gauge::TwoImages`] and fewer
/// than 3 constant points, the first variable image constant (if no image is) and the scale
/// through one translation coordinate of a second one.
fn gauge_mask(
    problem: &BaProblem,
    gauge: Gauge,
    order: &[u32],
    image_state: &[BlockState],
    point_state: &[BlockState],
    img_used: &[bool],
) -> Vec<[bool; 6]> {
    let n_img = problem.images.len();
    let mut pose_mask = vec![[false; 6]; n_img];
    let mut const_pts = 0usize;
    let mut last = usize::MAX;
    for &k in order {
        let p = problem.observations[k as usize].point;
        if p != last && point_state[p] == BlockState::Constant {
            const_pts += 1;
        }
        last = p;
    }
    if gauge != Gauge::TwoImages || const_pts >= 3 {
        return pose_mask;
    }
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
    pose_mask
}

/// The camera-side blocks: one per participating variable pose not wholly fixed by the gauge,
/// then one per participating non-constant camera with refined intrinsics; and the gauge-masked
/// coordinates.
fn camera_blocks(
    problem: &BaProblem,
    sel: &BaSelection,
    options: &BaOptions,
    image_state: &[BlockState],
    img_used: &[bool],
    pose_mask: &[[bool; 6]],
) -> CameraBlocks {
    let n_img = problem.images.len();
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
    CameraBlocks {
        blocks,
        nc,
        image_block,
        camera_block,
        camera_int,
        nint,
        masked,
    }
}

/// The participating points of the `n_res` residual blocks (`res_at`, sorted by point), their
/// CSR and variable slots.
fn point_index(
    n_res: usize,
    point_state: &[BlockState],
    res_at: &impl Fn(usize) -> Res,
) -> PointIndex {
    let mut pts = Vec::new();
    let mut pt_ptr = vec![0usize];
    let mut pt_var = Vec::new();
    let mut n_var_pts = 0;
    for k in 0..n_res {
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
    if n_res > 0 {
        pt_ptr.push(n_res);
    }
    PointIndex {
        pts,
        pt_ptr,
        pt_var,
        n_var_pts,
    }
}

/// Pattern of the reduced camera system (lower block triangle): the blocks each point couples
/// (all pairs for a variable point, the diagonal for a constant one), each residual block's
/// pose–intrinsics pair, and every diagonal block.
fn reduced_pattern(
    blocks: &[Block],
    pi: &PointIndex,
    res_at: &impl Fn(usize) -> Res,
) -> BlockPattern {
    let mut cols: Vec<Vec<u32>> = vec![Vec::new(); blocks.len()];
    let mut scratch: Vec<u32> = Vec::new();
    for (j, w) in pi.pt_ptr.windows(2).enumerate() {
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
        if pi.pt_var[j] != NONE {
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
    BlockPattern {
        cols: pcols,
        num_values,
    }
}

/// Variable points whose depth is unconstrained: < 2 distinct centres or rays within 0.01°.
fn count_underconstrained(
    problem: &BaProblem,
    pi: &PointIndex,
    res_at: &impl Fn(usize) -> Res,
) -> usize {
    let mut underconstrained = 0;
    let min_cos = (0.01f64.to_radians()).cos();
    for (j, w) in pi.pt_ptr.windows(2).enumerate() {
        if pi.pt_var[j] == NONE {
            continue;
        }
        let x = problem.points[pi.pts[j] as usize];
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
    underconstrained
}
