//! Evaluation at a parameter state: the cost, each residual block's robust-corrected Jacobians,
//! and the linearisation (gradient, JᵀJ diagonal, point blocks V) that every LM step starts from.

use rayon::prelude::*;

use super::{
    eval_jac, residual_sq, split_per_chunk, BaObservation, JacobianCache, PointData, Res, ResJac,
    Setup, Solver, State, NONE, RES_CHUNK,
};
use crate::bundle_adjustment::loss::{Corrector, LossFunction};
use faer::Mat;

impl<'a> Solver<'a> {
    pub(super) fn new(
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
    pub(super) fn cost(&self, st: &State) -> Option<f64> {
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
    pub(super) fn eval_residual(
        &self,
        st: &State,
        r: &Res,
        j: &mut ResJac,
        ji: &mut [f64],
    ) -> Option<f64> {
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
    pub(super) fn eval_point(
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
    pub(super) fn eval_point_into(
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
    pub(super) fn point_jacobians<'b>(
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
    pub(super) fn linearize(&mut self, st: &State) -> Option<f64> {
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

    pub(super) fn set_jacobi_scaling(&mut self, enabled: bool) {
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

    pub(super) fn gradient_max_norm(&self) -> f64 {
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
    pub(super) fn damping(h: f64, sc2: f64, radius: f64, min_d: f64, max_d: f64) -> f64 {
        (sc2 * h).clamp(min_d, max_d) / sc2 / radius
    }
}
