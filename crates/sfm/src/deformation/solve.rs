//! Levenberg-Marquardt on poses, rest points and the displacement field's spline controls, with
//! the points eliminated per point (Schur complement) into a dense system of the poses and the
//! controls, which couple every observation of a time span.

use super::field::{spline_basis, Binding};
use endosfm_geometry::{Camera, Rigid3};
use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix3, UnitQuaternion, Vector2, Vector3};
use rayon::prelude::*;

/// One observation of a point.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Obs {
    pub image: u32,
    pub uv: Vector2<f64>,
}

/// The problem the solver edits in place.
pub(crate) struct Problem<'a> {
    pub cameras: Vec<&'a Camera>,
    pub poses: Vec<Rigid3>,
    pub times: Vec<f64>,
    pub points: Vec<Vector3<f64>>,
    pub tracks: Vec<Vec<Obs>>,
    pub bindings: Vec<Binding>,
    pub normals: Vec<Vector3<f64>>,
    /// Spline controls, node-major: node n, knot k at `n * num_control + k`.
    pub control: Vec<f64>,
    pub num_control: usize,
    pub t0: f64,
    pub knot_spacing: f64,
    /// Prior residual rows on the controls (sparse: index, coefficient).
    pub prior_rows: Vec<Vec<(usize, f64)>>,
    /// Weight of the prior on the camera centres' second differences (pixels per model unit).
    pub camera_smoothness: f64,
    /// Huber threshold (pixels).
    pub huber_px: f64,
    /// The image held fixed (gauge).
    pub fixed_image: usize,
}

/// What a solve did.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SolveReport {
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
}

fn huber(s: f64, d: f64) -> f64 {
    if s <= d * d {
        s
    } else {
        2.0 * d * s.sqrt() - d * d
    }
}

/// sqrt of the IRLS weight of a squared residual `s` under Huber.
fn huber_sqrt_weight(s: f64, d: f64) -> f64 {
    if s <= d * d {
        1.0
    } else {
        (d / s.sqrt()).sqrt()
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

impl Problem<'_> {
    fn num_nodes(&self) -> usize {
        self.normals.len()
    }

    fn pose_offset(&self, image: usize) -> Option<usize> {
        match image.cmp(&self.fixed_image) {
            std::cmp::Ordering::Less => Some(6 * image),
            std::cmp::Ordering::Equal => None,
            std::cmp::Ordering::Greater => Some(6 * (image - 1)),
        }
    }

    fn control_offset(&self) -> usize {
        6 * (self.poses.len() - 1)
    }

    /// Size of the reduced system: the free poses and the controls.
    pub fn num_global(&self) -> usize {
        self.control_offset() + self.control.len()
    }

    /// The world position of point `p` at time `t` given the controls.
    fn moved(&self, p: usize, t: f64, control: &[f64], x: &Vector3<f64>) -> Vector3<f64> {
        if self.num_nodes() == 0 {
            return *x;
        }
        let (k0, basis) = spline_basis(self.t0, self.knot_spacing, self.num_control, t);
        let b = &self.bindings[p];
        let mut d = *x;
        for j in 0..b.len {
            let n = b.nodes[j] as usize;
            let c = &control[n * self.num_control + k0..n * self.num_control + k0 + 4];
            let v = basis[0] * c[0] + basis[1] * c[1] + basis[2] * c[2] + basis[3] * c[3];
            d += self.normals[n] * (b.weights[j] * v);
        }
        d
    }

    fn residual(
        &self,
        p: usize,
        o: &Obs,
        poses: &[Rigid3],
        control: &[f64],
        x: &Vector3<f64>,
    ) -> Option<Vector2<f64>> {
        let i = o.image as usize;
        let xw = self.moved(p, self.times[i], control, x);
        let pc = poses[i].transform_point(&xw);
        self.cameras[i].project(&pc).map(|uv| uv - o.uv)
    }

    fn prior_cost(&self, control: &[f64]) -> f64 {
        self.prior_rows
            .iter()
            .map(|row| {
                let r: f64 = row.iter().map(|&(i, a)| a * control[i]).sum();
                r * r
            })
            .sum()
    }

    /// Robust cost of the observations and the priors at the given state.
    fn cost_at(&self, poses: &[Rigid3], control: &[f64], points: &[Vector3<f64>]) -> f64 {
        let data: f64 = (0..self.points.len())
            .into_par_iter()
            .map(|p| {
                self.tracks[p]
                    .iter()
                    .map(|o| match self.residual(p, o, poses, control, &points[p]) {
                        Some(r) => huber(r.norm_squared(), self.huber_px),
                        // A point behind the camera costs like a gross outlier.
                        None => huber(1e4, self.huber_px),
                    })
                    .sum::<f64>()
            })
            .collect::<Vec<f64>>()
            .iter()
            .sum();
        data + self.prior_cost(control) + self.camera_prior_cost(poses)
    }

    /// Second differences of consecutive camera centres, weighted.
    fn camera_prior_cost(&self, poses: &[Rigid3]) -> f64 {
        if self.camera_smoothness == 0.0 {
            return 0.0;
        }
        poses
            .windows(3)
            .map(|w| {
                let e =
                    (w[0].center() - 2.0 * w[1].center() + w[2].center()) * self.camera_smoothness;
                e.norm_squared()
            })
            .sum()
    }

    /// Reprojection error of one observation of point `p` at the current state (pixels).
    pub fn reprojection_error(&self, p: usize, o: &Obs) -> Option<f64> {
        self.residual(p, o, &self.poses, &self.control, &self.points[p])
            .map(|r| r.norm())
    }

    /// Current robust cost.
    pub fn cost(&self) -> f64 {
        self.cost_at(&self.poses, &self.control, &self.points)
    }

    /// Robust cost per observation of `tracks` (other observations of the same points), at the
    /// current state: the held-out error.
    pub fn held_out_cost(&self, tracks: &[Vec<Obs>]) -> (f64, usize) {
        let mut sum = 0.0;
        let mut n = 0;
        for (p, track) in tracks.iter().enumerate() {
            for o in track {
                let s = match self.residual(p, o, &self.poses, &self.control, &self.points[p]) {
                    Some(r) => r.norm_squared(),
                    None => 1e4,
                };
                sum += huber(s, self.huber_px);
                n += 1;
            }
        }
        (sum, n)
    }

    /// Runs Levenberg-Marquardt for at most `max_iterations` accepted steps.
    pub fn solve(&mut self, max_iterations: usize) -> SolveReport {
        let mut cost = self.cost();
        let mut report = SolveReport {
            initial_cost: cost,
            final_cost: cost,
            iterations: 0,
        };
        let mut mu = 1e-4;
        let mut tries = 0;
        while report.iterations < max_iterations && tries < 12 {
            let Some(step) = self.step(mu) else {
                mu *= 10.0;
                tries += 1;
                continue;
            };
            let new_cost = self.cost_at(&step.poses, &step.control, &step.points);
            if new_cost.is_finite() && new_cost < cost {
                let gain = (cost - new_cost) / cost.max(1e-300);
                self.poses = step.poses;
                self.control = step.control;
                self.points = step.points;
                cost = new_cost;
                report.iterations += 1;
                mu = (mu / 3.0).max(1e-10);
                tries = 0;
                if gain < 1e-6 {
                    break;
                }
            } else {
                mu *= 4.0;
                tries += 1;
            }
        }
        report.final_cost = cost;
        report
    }

    /// One damped Gauss-Newton step, or `None` when the reduced system is not positive definite.
    fn step(&self, mu: f64) -> Option<State> {
        let g = self.num_global();
        let mut s = DMatrix::<f64>::zeros(g, g);
        let mut rhs = DVector::<f64>::zeros(g);
        let mut diag = DVector::<f64>::zeros(g);
        let mut eliminated: Vec<Eliminated> = Vec::with_capacity(self.points.len());
        // Points are eliminated in parallel in fixed batches and scattered in point order, so
        // the sums do not depend on the thread count.
        for batch in (0..self.points.len()).collect::<Vec<_>>().chunks(512) {
            let local: Vec<Eliminated> = batch
                .par_iter()
                .map(|&p| self.eliminate_point(p, mu))
                .collect();
            for e in local {
                let n = e.index.len();
                for a in 0..n {
                    let ia = e.index[a];
                    rhs[ia] += e.rhs[a];
                    diag[ia] += e.diag[a];
                    for b in 0..n {
                        s[(ia, e.index[b])] += e.schur[(a, b)];
                    }
                }
                eliminated.push(Eliminated {
                    schur: DMatrix::zeros(0, 0),
                    ..e
                });
            }
        }
        let off = self.control_offset();
        for row in &self.prior_rows {
            let r: f64 = row.iter().map(|&(i, a)| a * self.control[i]).sum();
            for &(i, a) in row {
                rhs[off + i] += a * r;
                diag[off + i] += a * a;
                for &(j, b) in row {
                    s[(off + i, off + j)] += a * b;
                }
            }
        }
        self.add_camera_prior(&mut s, &mut rhs, &mut diag);
        for i in 0..g {
            s[(i, i)] += mu * diag[i].max(1e-9);
        }
        let chol = s.cholesky()?;
        let dg = chol.solve(&(-rhs));
        if !dg.iter().all(|v| v.is_finite()) {
            return None;
        }
        let mut poses = self.poses.clone();
        for (i, pose) in poses.iter_mut().enumerate() {
            if let Some(o) = self.pose_offset(i) {
                let w = Vector3::new(dg[o], dg[o + 1], dg[o + 2]);
                let dt = Vector3::new(dg[o + 3], dg[o + 4], dg[o + 5]);
                let q = UnitQuaternion::from_scaled_axis(w);
                *pose = Rigid3::new(q * pose.rotation, q * pose.translation + dt);
            }
        }
        let control: Vec<f64> = (0..self.control.len())
            .map(|k| self.control[k] + dg[off + k])
            .collect();
        let points = eliminated
            .par_iter()
            .enumerate()
            .map(|(p, e)| {
                let mut b = e.point_rhs;
                for (a, &ia) in e.index.iter().enumerate() {
                    b += e.w.row(a).transpose() * dg[ia];
                }
                self.points[p] - e.v_inv * b
            })
            .collect();
        Some(State {
            poses,
            control,
            points,
        })
    }

    /// The camera-centre prior's normal equations. A centre C = -Rᵀt moves by dC = -Rᵀ δt under
    /// the step (the rotation turns about the centre).
    fn add_camera_prior(
        &self,
        s: &mut DMatrix<f64>,
        rhs: &mut DVector<f64>,
        diag: &mut DVector<f64>,
    ) {
        if self.camera_smoothness == 0.0 {
            return;
        }
        let a = self.camera_smoothness;
        for i in 0..self.poses.len().saturating_sub(2) {
            let trio = [i, i + 1, i + 2];
            let coef = [1.0, -2.0, 1.0];
            let e = (self.poses[i].center() - 2.0 * self.poses[i + 1].center()
                + self.poses[i + 2].center())
                * a;
            let blocks: Vec<(usize, Matrix3<f64>)> = trio
                .iter()
                .zip(coef)
                .filter_map(|(&j, c)| {
                    let o = self.pose_offset(j)?;
                    let rt = self.poses[j]
                        .rotation
                        .to_rotation_matrix()
                        .into_inner()
                        .transpose();
                    Some((o + 3, rt * (-a * c)))
                })
                .collect();
            for (oa, ja) in &blocks {
                let g = ja.transpose() * e;
                for r in 0..3 {
                    rhs[oa + r] += g[r];
                }
                for (ob, jb) in &blocks {
                    let h = ja.transpose() * jb;
                    for r in 0..3 {
                        for c in 0..3 {
                            s[(oa + r, ob + c)] += h[(r, c)];
                        }
                    }
                }
                let h = ja.transpose() * ja;
                for r in 0..3 {
                    diag[oa + r] += h[(r, r)];
                }
            }
        }
    }

    /// The point's normal equations with the point eliminated: its block of the reduced system.
    fn eliminate_point(&self, p: usize, mu: f64) -> Eliminated {
        let x = self.points[p];
        let track = &self.tracks[p];
        let bind = &self.bindings.get(p).copied().unwrap_or_default();
        let coff = self.control_offset();
        // Global indices this point touches.
        let mut index: Vec<usize> = Vec::new();
        for o in track {
            if let Some(po) = self.pose_offset(o.image as usize) {
                index.extend(po..po + 6);
            }
            if self.num_nodes() > 0 {
                let (k0, _) = spline_basis(
                    self.t0,
                    self.knot_spacing,
                    self.num_control,
                    self.times[o.image as usize],
                );
                for j in 0..bind.len {
                    let base = coff + bind.nodes[j] as usize * self.num_control + k0;
                    index.extend(base..base + 4);
                }
            }
        }
        index.sort_unstable();
        index.dedup();
        let n = index.len();
        let pos = |gi: usize| index.binary_search(&gi).expect("index was collected");
        let mut schur = DMatrix::<f64>::zeros(n, n);
        let mut rhs = vec![0.0; n];
        let mut diag = vec![0.0; n];
        let mut w = DMatrix::<f64>::zeros(n, 3);
        let mut v = Matrix3::<f64>::zeros();
        let mut point_rhs = Vector3::<f64>::zeros();
        let mut cols: Vec<usize> = Vec::with_capacity(22);
        let mut jg: Vec<Vector2<f64>> = Vec::with_capacity(22);
        for o in track {
            let i = o.image as usize;
            let t = self.times[i];
            let xw = self.moved(p, t, &self.control, &x);
            let pose = &self.poses[i];
            let pc = pose.transform_point(&xw);
            let Some(pj) = self.cameras[i].project_with_jacobians(&pc) else {
                continue;
            };
            let r = pj.uv - o.uv;
            let sw = huber_sqrt_weight(r.norm_squared(), self.huber_px);
            let r = r * sw;
            let dpc: Matrix2x3<f64> = pj.d_point * sw;
            let rot = pose.rotation.to_rotation_matrix().into_inner();
            let jp: Matrix2x3<f64> = dpc * rot;
            cols.clear();
            jg.clear();
            if let Some(po) = self.pose_offset(i) {
                // x_cam = exp(ω) R x + t + δt: d/dω = -[R x]×, d/dδt = I.
                let jw = dpc * (-skew(&(pose.rotation * xw)));
                for c in 0..3 {
                    cols.push(po + c);
                    jg.push(jw.column(c).into_owned());
                }
                for c in 0..3 {
                    cols.push(po + 3 + c);
                    jg.push(dpc.column(c).into_owned());
                }
            }
            if self.num_nodes() > 0 {
                let (k0, basis) = spline_basis(self.t0, self.knot_spacing, self.num_control, t);
                for j in 0..bind.len {
                    let nd = bind.nodes[j] as usize;
                    let along = jp * self.normals[nd] * bind.weights[j];
                    for (c, b) in basis.iter().enumerate() {
                        cols.push(coff + nd * self.num_control + k0 + c);
                        jg.push(along * *b);
                    }
                }
            }
            v += jp.transpose() * jp;
            point_rhs += jp.transpose() * r;
            let local: Vec<usize> = cols.iter().map(|&c| pos(c)).collect();
            for (a, ja) in jg.iter().enumerate() {
                let la = local[a];
                rhs[la] += ja.dot(&r);
                let jw = jp.transpose() * ja;
                for c in 0..3 {
                    w[(la, c)] += jw[c];
                }
                for (b, jb) in jg.iter().enumerate() {
                    schur[(la, local[b])] += ja.dot(jb);
                }
            }
        }
        for a in 0..n {
            diag[a] = schur[(a, a)];
        }
        let mut vd = v;
        for c in 0..3 {
            vd[(c, c)] += mu * v[(c, c)].max(1e-9) + 1e-12;
        }
        let v_inv = vd.try_inverse().unwrap_or_else(Matrix3::zeros);
        // S -= W V⁻¹ Wᵀ, rhs -= W V⁻¹ b_p.
        let wv = &w * v_inv;
        schur -= &wv * w.transpose();
        let corr = &wv * point_rhs;
        for a in 0..n {
            rhs[a] -= corr[a];
        }
        Eliminated {
            index,
            schur,
            rhs,
            diag,
            w,
            v_inv,
            point_rhs,
        }
    }
}

struct Eliminated {
    index: Vec<usize>,
    schur: DMatrix<f64>,
    rhs: Vec<f64>,
    diag: Vec<f64>,
    w: DMatrix<f64>,
    v_inv: Matrix3<f64>,
    point_rhs: Vector3<f64>,
}

struct State {
    poses: Vec<Rigid3>,
    control: Vec<f64>,
    points: Vec<Vector3<f64>>,
}
