//! One LM step: eliminate the points from the damped normal equations (Schur complement),
//! solve the reduced camera system, back-substitute the point updates.

use std::time::Instant;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::solvers::Solve;
use faer::sparse::SparseColMatRef;
use faer::{Mat, MatMut, Side};
use nalgebra::Matrix3;
use rayon::prelude::*;

use super::{Factor, PointData, Res, ResJac, Setup, Solver, State, NONE};
use crate::bundle_adjustment::problem::SolverOptions;

/// One camera-side W block (size × 3, row-major; at most 16 rows).
type WBlock = [[f64; 3]; 16];

/// LM damping parameters of one step (see [`Solver::damping`]).
#[derive(Clone, Copy)]
struct Damping {
    radius: f64,
    min_d: f64,
    max_d: f64,
}

/// Per-chunk scratch of the Schur elimination, reused from point to point.
struct SchurScratch {
    jac: Vec<ResJac>,
    jint: Vec<f64>,
    /// Per point: distinct blocks and their W = Σ Jbᵀ Jp (size × 3, row-major).
    /// Ids and values apart: the id search stays in one cache line.
    wb_ids: Vec<u32>,
    wb_vals: Vec<WBlock>,
    order: Vec<usize>,
    z: Vec<WBlock>,
    /// W_b transposed (3 × size), in sorted block order: the pair kernel's rows.
    wt: Vec<[[f64; 16]; 3]>,
    /// Slot of each camera-side block in wb_ids for the current point (NONE if absent).
    slot: Vec<u32>,
}

impl SchurScratch {
    fn new(s: &Setup) -> Self {
        let stride = 2 * s.nint;
        Self {
            jac: Vec::with_capacity(32),
            jint: Vec::with_capacity(32 * stride),
            wb_ids: Vec::with_capacity(32),
            wb_vals: Vec::with_capacity(32),
            order: Vec::with_capacity(32),
            z: Vec::with_capacity(32),
            wt: Vec::with_capacity(32),
            slot: vec![NONE; s.blocks.len()],
        }
    }
}

impl<'a> Solver<'a> {
    /// Solves the damped normal equations by Schur elimination. Returns the step (camera side
    /// then variable point slots) and the model cost decrease, or None on a numerical failure.
    pub(super) fn solve_step(
        &mut self,
        st: &State,
        radius: f64,
        opts: &SolverOptions,
    ) -> Option<(Vec<f64>, f64)> {
        let damp = Damping {
            radius,
            min_d: opts.min_lm_diagonal,
            max_d: opts.max_lm_diagonal,
        };
        let t_schur = Instant::now();
        // 1. Eliminate points chunk by chunk (each point's Jacobians evaluated on the fly).
        let (mut sv, mut rhs) = self.eliminate_points(st, damp)?;
        // 2. Camera-side damping; gauge-fixed coordinates become identity rows.
        self.damp_reduced_system(&mut sv, &mut rhs, damp);
        // 3. Reduced camera system.
        let t_factor = Instant::now();
        self.t_schur += t_schur.elapsed().as_secs_f64();
        let dc = self.solve_reduced_system(&sv, rhs)?;
        self.t_factor += t_factor.elapsed().as_secs_f64();
        let t_back = Instant::now();
        // 4. Back-substitute points and accumulate the model decrease −(Jδ)·r − ½|Jδ|².
        let (dp, model) = self.back_substitute(st, &dc)?;
        let mut delta = dc;
        delta.extend_from_slice(&dp);
        self.t_schur += t_back.elapsed().as_secs_f64();
        Some((delta, model))
    }

    /// The reduced camera system S (block values of `setup.pattern`) and right-hand side,
    /// summed over the point chunks in chunk order; stores each variable point's V⁻¹.
    fn eliminate_points(&mut self, st: &State, damp: Damping) -> Option<(Vec<f64>, Vec<f64>)> {
        let cl = self.setup.chunk_len();
        let mut pdata = std::mem::take(&mut self.pdata);
        let this = &*self;
        let parts: Vec<Option<(Vec<f64>, Vec<f64>)>> = pdata
            .par_chunks_mut(cl)
            .enumerate()
            .map(|(ci, pd)| this.eliminate_chunk(st, ci, pd, damp))
            .collect();
        self.pdata = pdata;
        let parts: Vec<(Vec<f64>, Vec<f64>)> = parts.into_iter().collect::<Option<Vec<_>>>()?;
        Some(sum_chunk_parts(parts, self.setup.nc))
    }

    /// Schur elimination of point chunk `ci` (points `pd`, visited in `setup.elim_order`):
    /// its contribution to S and to the right-hand side.
    fn eliminate_chunk(
        &self,
        st: &State,
        ci: usize,
        pd: &mut [PointData],
        damp: Damping,
    ) -> Option<(Vec<f64>, Vec<f64>)> {
        let s = self.setup;
        let cl = s.chunk_len();
        let mut sv = vec![0.0; s.pattern.num_values];
        let mut rhs = vec![0.0; s.nc];
        let mut sc = SchurScratch::new(s);
        for &jj in &s.elim_order[ci * cl..ci * cl + pd.len()] {
            let jj = jj as usize;
            let j = ci * cl + jj;
            self.accumulate_point(st, j, &mut sc, &mut sv, &mut rhs)?;
            if s.pt_var[j] == NONE {
                continue;
            }
            self.eliminate_point(j, &mut pd[jj], &mut sc, &mut sv, &mut rhs, damp)?;
        }
        Some((sv, rhs))
    }

    /// Adds point `j`'s residual blocks to the camera-side JᵀJ blocks and −Jᵀr, and (variable
    /// point) collects its W blocks into `sc`.
    fn accumulate_point(
        &self,
        st: &State,
        j: usize,
        sc: &mut SchurScratch,
        sv: &mut [f64],
        rhs: &mut [f64],
    ) -> Option<()> {
        let s = self.setup;
        let stride = 2 * s.nint;
        let var = s.pt_var[j] != NONE;
        for &b in &sc.wb_ids {
            sc.slot[b as usize] = NONE;
        }
        sc.wb_ids.clear();
        sc.wb_vals.clear();
        let (jac, jint) = self.point_jacobians(st, j, &mut sc.jac, &mut sc.jint)?;
        let lo = s.pt_ptr[j];
        for k in lo..s.pt_ptr[j + 1] {
            let r = &s.res(self.obs, k);
            let jk = &jac[k - lo];
            let ji = &jint[(k - lo) * stride..(k - lo + 1) * stride];
            add_camera_terms(s, r, jk, ji, sv, rhs);
            if !var {
                continue;
            }
            for (blk, is_pose) in [(r.pose_block, true), (r.int_block, false)] {
                if blk == NONE {
                    continue;
                }
                let pos = match sc.slot[blk as usize] {
                    NONE => {
                        sc.slot[blk as usize] = sc.wb_ids.len() as u32;
                        sc.wb_ids.push(blk);
                        sc.wb_vals.push([[0.0; 3]; 16]);
                        sc.wb_ids.len() - 1
                    }
                    x => x as usize,
                };
                let n = s.blocks[blk as usize].size;
                add_w_terms(&mut sc.wb_vals[pos], jk, ji, is_pose, n);
            }
        }
        Some(())
    }

    /// Eliminates variable point `j` (data `p`, W blocks in `sc`): V⁻¹ of its damped block,
    /// Z_a = W_a V⁻¹; S_ab −= Z_a W_bᵀ (a ≥ b); rhs_a += Z_a g_p. None if V is not invertible.
    fn eliminate_point(
        &self,
        j: usize,
        p: &mut PointData,
        sc: &mut SchurScratch,
        sv: &mut [f64],
        rhs: &mut [f64],
        damp: Damping,
    ) -> Option<()> {
        let s = self.setup;
        let scale_p = &self.scale_p;
        let mut vm = Matrix3::from_fn(|a, b| p.v[a][b]);
        for a in 0..3 {
            vm[(a, a)] += Self::damping(
                p.v[a][a],
                scale_p[j][a],
                damp.radius,
                damp.min_d,
                damp.max_d,
            );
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
        sc.order.clear();
        sc.order.extend(0..sc.wb_ids.len());
        let ids = &sc.wb_ids;
        sc.order.sort_unstable_by_key(|&x| ids[x]);
        sc.z.clear();
        sc.wt.clear();
        for &x in sc.order.iter() {
            let blk = sc.wb_ids[x];
            let w = &sc.wb_vals[x];
            let n = s.blocks[blk as usize].size;
            let mut za = [[0.0; 3]; 16];
            let mut wtb = [[0.0; 16]; 3];
            for a in 0..n {
                for c in 0..3 {
                    za[a][c] =
                        w[a][0] * vinv[(0, c)] + w[a][1] * vinv[(1, c)] + w[a][2] * vinv[(2, c)];
                    wtb[c][a] = w[a][c];
                }
            }
            let o = s.blocks[blk as usize].offset;
            for a in 0..n {
                rhs[o + a] += za[a][0] * p.gp[0] + za[a][1] * p.gp[1] + za[a][2] * p.gp[2];
            }
            sc.z.push(za);
            sc.wt.push(wtb);
        }
        subtract_pairs(s, &sc.wb_ids, &sc.order, &sc.z, &sc.wt, sv);
        Some(())
    }

    /// Adds the LM damping to the camera-side diagonal of S and turns gauge-fixed coordinates
    /// into identity rows with a zero right-hand side.
    fn damp_reduced_system(&self, sv: &mut [f64], rhs: &mut [f64], damp: Damping) {
        let s = self.setup;
        for (b, bl) in s.blocks.iter().enumerate() {
            let off = s.pattern.offset(b as u32, b as u32);
            for a in 0..bl.size {
                let i = bl.offset + a;
                sv[off + a * bl.size + a] += Self::damping(
                    self.diag_c[i],
                    self.scale_c[i],
                    damp.radius,
                    damp.min_d,
                    damp.max_d,
                );
            }
        }
        for &m in &s.masked {
            let (b, a) = s.block_of(m);
            let bl = s.blocks[b];
            let off = s.pattern.offset(b as u32, b as u32);
            sv[off + a * bl.size + a] = 1.0;
            rhs[m] = 0.0;
        }
    }

    /// Solves S δc = rhs with the dense or sparse Cholesky of the setup. None if the
    /// factorisation fails or the solution is not finite.
    fn solve_reduced_system(&mut self, sv: &[f64], rhs: Vec<f64>) -> Option<Vec<f64>> {
        let s = self.setup;
        let nc = s.nc;
        let mut dc = rhs;
        if nc == 0 {
            return Some(dc);
        }
        match &s.factor {
            Factor::Dense => solve_dense(s, &mut self.dense, sv, &mut dc)?,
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
        Some(dc)
    }

    /// The variable points' updates (in slot order) given the camera step `dc`, and the model
    /// decrease −(Jδ)·r − ½|Jδ|² summed over the chunks in order.
    fn back_substitute(&self, st: &State, dc: &[f64]) -> Option<(Vec<f64>, f64)> {
        let s = self.setup;
        let mut dp = vec![0.0; 3 * s.n_var_pts];
        let partial: Vec<Option<(Vec<f64>, f64)>> = (0..s.num_chunks())
            .into_par_iter()
            .map(|ci| self.back_substitute_chunk(st, ci, dc))
            .collect();
        let partial: Vec<(Vec<f64>, f64)> = partial.into_iter().collect::<Option<_>>()?;
        let mut model = 0.0;
        let mut w = 0;
        for (out, m) in partial {
            dp[w..w + out.len()].copy_from_slice(&out);
            w += out.len();
            model += m;
        }
        Some((dp, model))
    }

    /// [`Self::back_substitute`] for point chunk `ci`: its variable points' updates and its
    /// part of the model decrease.
    fn back_substitute_chunk(&self, st: &State, ci: usize, dc: &[f64]) -> Option<(Vec<f64>, f64)> {
        let s = self.setup;
        let cl = s.chunk_len();
        let stride = 2 * s.nint;
        let lo = (ci * cl).min(s.pts.len());
        let hi = ((ci + 1) * cl).min(s.pts.len());
        let mut out = Vec::new();
        let mut model = 0.0;
        let mut jac: Vec<ResJac> = Vec::with_capacity(32);
        let mut jint: Vec<f64> = Vec::with_capacity(32 * stride);
        for j in lo..hi {
            let mut jc: Vec<[f64; 2]> = Vec::new();
            let mut t = [0.0; 3];
            let (jac, jint) = self.point_jacobians(st, j, &mut jac, &mut jint)?;
            let k0 = s.pt_ptr[j];
            for k in k0..s.pt_ptr[j + 1] {
                let x = k - k0;
                let v = Self::camera_jdelta(
                    s,
                    &jac[x],
                    &jint[x * stride..(x + 1) * stride],
                    &s.res(self.obs, k),
                    dc,
                );
                jc.push(v);
                for a in 0..3 {
                    t[a] += jac[x].jpt[a][0] * v[0] + jac[x].jpt[a][1] * v[1];
                }
            }
            let mut d = [0.0; 3];
            if s.pt_var[j] != NONE {
                let p = &self.pdata[j];
                for a in 0..3 {
                    t[a] += p.gp[a];
                }
                for a in 0..3 {
                    d[a] = -(p.vinv[a][0] * t[0] + p.vinv[a][1] * t[1] + p.vinv[a][2] * t[2]);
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
                model -= v[0] * jk.r[0] + v[1] * jk.r[1] + 0.5 * (v[0] * v[0] + v[1] * v[1]);
            }
        }
        Some((out, model))
    }

    /// J_c δc of one residual block: its camera-side columns times the camera step.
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

/// Adds one residual block's camera-side terms: Jbᵀ Jb to the diagonal blocks of its pose and
/// intrinsics, their cross block, and −Jbᵀ r to the right-hand side.
#[inline]
fn add_camera_terms(s: &Setup, r: &Res, jk: &ResJac, ji: &[f64], sv: &mut [f64], rhs: &mut [f64]) {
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
                    sv[off + a * 6 + b] +=
                        ji[2 * a] * jk.jpose[b][0] + ji[2 * a + 1] * jk.jpose[b][1];
                }
            }
        } else {
            let off = s.pattern.offset(pb, ib);
            for a in 0..6 {
                for b in 0..n {
                    sv[off + a * n + b] +=
                        jk.jpose[a][0] * ji[2 * b] + jk.jpose[a][1] * ji[2 * b + 1];
                }
            }
        }
    }
}

/// W += Jbᵀ Jp for one residual block: the pose columns (`is_pose`) or the `n` intrinsics
/// columns of `ji`.
#[inline]
fn add_w_terms(w: &mut WBlock, jk: &ResJac, ji: &[f64], is_pose: bool, n: usize) {
    if is_pose {
        for a in 0..6 {
            for c in 0..3 {
                w[a][c] += jk.jpose[a][0] * jk.jpt[c][0] + jk.jpose[a][1] * jk.jpt[c][1];
            }
        }
    } else {
        for a in 0..n {
            for c in 0..3 {
                w[a][c] += ji[2 * a] * jk.jpt[c][0] + ji[2 * a + 1] * jk.jpt[c][1];
            }
        }
    }
}

/// Sums the chunks' (S, rhs) contributions into the first one's buffers.
fn sum_chunk_parts(mut parts: Vec<(Vec<f64>, Vec<f64>)>, nc: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut sv, mut rhs) = parts.swap_remove(0);
    // swap_remove moved the last chunk to 0; keep a fixed summation order regardless.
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
    (sv, rhs)
}

/// Solves S δc = `dc` in place with a dense Cholesky of S scattered into `m`.
fn solve_dense(s: &Setup, m: &mut Mat<f64>, sv: &[f64], dc: &mut [f64]) -> Option<()> {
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
    let nc = s.nc;
    llt.solve_in_place(MatMut::from_column_major_slice_mut(dc, nc, 1));
    Some(())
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
