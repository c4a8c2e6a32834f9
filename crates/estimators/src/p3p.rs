//! Absolute camera pose from 2D-3D correspondences on unit bearing vectors (fisheye-safe):
//! Lambda Twist P3P (Persson & Nordberg, ECCV 2018) as minimal solver, the crate's [`LoRansac`]
//! with an MSAC score on angular errors ([`AbsolutePoseEstimator`]), and Levenberg-Marquardt
//! refinement with a Cauchy-weighted tangent-plane cost, iterated with the inlier set to a fixed
//! point.

use crate::linalg::{real_cubic_roots, real_quadratic_roots};
use endosfm_geometry::Rigid3;
use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::ransac::{Estimator, LoRansac, RansacOptions};

/// Two unit vectors orthogonal to `b` and to each other (a basis of its tangent plane), as used by
/// tangent-plane residuals on bearing vectors.
pub fn tangent_basis(b: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if b.x.abs() < 0.6 {
        Vector3::x()
    } else if b.y.abs() < 0.6 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let u = b.cross(&helper).normalize();
    let v = b.cross(&u);
    (u, v)
}

/// The angle (radians) between a unit bearing and the ray to `p_cam`.
pub fn angular_error(b: &Vector3<f64>, p_cam: &Vector3<f64>) -> f64 {
    b.cross(p_cam).norm().atan2(b.dot(p_cam))
}

/// The three P3P depth equations `λᵢ² + λⱼ² + bᵢⱼ λᵢ λⱼ = aᵢⱼ` for the pairs (1,2), (1,3), (2,3)
/// (the law of cosines on the triangle camera, point i, point j): `aᵢⱼ = |xᵢ - xⱼ|²` from the
/// world points, `bᵢⱼ = -2 yᵢ·yⱼ` from the unit bearings; as quadratic forms `λᵀ Mᵢⱼ λ = aᵢⱼ`.
struct DepthEquations {
    a12: f64,
    a13: f64,
    a23: f64,
    b12: f64,
    b13: f64,
    b23: f64,
    m12: Matrix3<f64>,
}

impl DepthEquations {
    /// `None` when two world points coincide.
    fn new(y: &[Vector3<f64>; 3], x: &[Vector3<f64>; 3]) -> Option<Self> {
        let a12 = (x[0] - x[1]).norm_squared();
        let a13 = (x[0] - x[2]).norm_squared();
        let a23 = (x[1] - x[2]).norm_squared();
        if a12 < 1e-18 || a13 < 1e-18 || a23 < 1e-18 {
            return None;
        }
        let b12 = -2.0 * y[0].dot(&y[1]);
        let m12 = Matrix3::new(1.0, b12 / 2.0, 0.0, b12 / 2.0, 1.0, 0.0, 0.0, 0.0, 0.0);
        Some(Self {
            a12,
            a13,
            a23,
            b12,
            b13: -2.0 * y[0].dot(&y[2]),
            b23: -2.0 * y[1].dot(&y[2]),
            m12,
        })
    }

    /// `D₁ = M₁₂ a₂₃ - M₂₃ a₁₂` and `D₂ = M₁₃ a₂₃ - M₂₃ a₁₃`: the two conics through which every
    /// solution passes (the scale `aᵢⱼ` eliminated pairwise).
    fn conics(&self) -> (Matrix3<f64>, Matrix3<f64>) {
        let (b13, b23) = (self.b13, self.b23);
        let m13 = Matrix3::new(1.0, 0.0, b13 / 2.0, 0.0, 0.0, 0.0, b13 / 2.0, 0.0, 1.0);
        let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, b23 / 2.0, 0.0, b23 / 2.0, 1.0);
        (
            self.m12 * self.a23 - m23 * self.a12,
            m13 * self.a23 - m23 * self.a13,
        )
    }

    /// The equations' residuals at depths `l`.
    fn residuals(&self, l: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            l.x * l.x + l.y * l.y + self.b12 * l.x * l.y - self.a12,
            l.x * l.x + l.z * l.z + self.b13 * l.x * l.z - self.a13,
            l.y * l.y + l.z * l.z + self.b23 * l.y * l.z - self.a23,
        )
    }

    /// The residuals' Jacobian in `l`.
    fn jacobian(&self, l: &Vector3<f64>) -> Matrix3<f64> {
        let (b12, b13, b23) = (self.b12, self.b13, self.b23);
        Matrix3::new(
            2.0 * l.x + b12 * l.y,
            2.0 * l.y + b12 * l.x,
            0.0,
            2.0 * l.x + b13 * l.z,
            0.0,
            2.0 * l.z + b13 * l.x,
            0.0,
            2.0 * l.y + b23 * l.z,
            2.0 * l.z + b23 * l.y,
        )
    }

    /// Newton steps on the three equations from `l`; `None` when the depths end non-positive or
    /// the equations are not met (a spurious root from an ill-conditioned γ).
    fn polish(&self, mut l: Vector3<f64>) -> Option<Vector3<f64>> {
        for _ in 0..5 {
            match self.jacobian(&l).try_inverse() {
                Some(ji) => l -= ji * self.residuals(&l),
                None => break,
            }
        }
        if l.iter().any(|&c| !(c > 0.0) || !c.is_finite()) {
            return None;
        }
        let r = self.residuals(&l);
        let relative = r.x.abs() / self.a12 + r.y.abs() / self.a13 + r.z.abs() / self.a23;
        (relative <= 1e-6).then_some(l)
    }
}

/// The roots γ of the cubic `det(D₁ + γ D₂) = 0`, where the conic `D₁ + γ D₂` degenerates into
/// two planes; largest |γ| first (the best conditioned in practice, the others fallbacks).
fn degenerate_conic_roots(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> Vec<f64> {
    // The cubic's coefficients interpolated exactly from four samples.
    let f = |g: f64| (d1 + d2 * g).determinant();
    let (f0, f1, fm1, f2) = (f(0.0), f(1.0), f(-1.0), f(2.0));
    let c0 = f0;
    let c2 = (f1 + fm1) / 2.0 - f0;
    let s = (f1 - fm1) / 2.0; // c1 + c3
    let c3 = (f2 - f0 - 4.0 * c2 - 2.0 * s) / 6.0;
    let c1 = s - c3;
    let mut gammas = real_cubic_roots(c3, c2, c1, c0);
    gammas.sort_by(|a, b| b.abs().total_cmp(&a.abs()));
    gammas
}

/// The positive depth vectors on the degenerate conic `D₀ = D₁ + γ D₂` (before polishing): its
/// two planes `n·λ = 0` from the eigenvectors of its nonzero eigenvalues (of opposite signs),
/// each intersected with a non-degenerate conic of the pencil and scaled to meet `λᵀ M₁₂ λ = a₁₂`.
fn depths_on_planes(
    eq: &DepthEquations,
    d1: &Matrix3<f64>,
    d2: &Matrix3<f64>,
    gamma: f64,
) -> Vec<Vector3<f64>> {
    let d0 = d1 + d2 * gamma;
    let eig = d0.symmetric_eigen();
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| {
        eig.eigenvalues[i]
            .abs()
            .total_cmp(&eig.eigenvalues[j].abs())
    });
    // idx[0] is the (near-)null direction of the degenerate conic.
    let (ia, ib) = (idx[1], idx[2]);
    let (mut sa, mut sb) = (eig.eigenvalues[ia], eig.eigenvalues[ib]);
    let (mut va, mut vb) = (
        eig.eigenvectors.column(ia).into_owned(),
        eig.eigenvectors.column(ib).into_owned(),
    );
    if sa < 0.0 {
        std::mem::swap(&mut sa, &mut sb);
        std::mem::swap(&mut va, &mut vb);
    }
    let mut out = Vec::new();
    if !(sa > 0.0 && sb < 0.0) {
        return out;
    }
    let s = (-sb / sa).sqrt();
    // Restricted quadratic form: use whichever of D1, D2 does not vanish on the planes.
    let dq = if gamma.abs() < 1.0 { d1 } else { d2 };
    for sign in [1.0, -1.0] {
        let n = va - vb * (sign * s);
        // λ = α u + β v in the plane n·λ = 0; the quadratic form in t = α/β, plus β = 0 when
        // its leading coefficient vanishes.
        let (u, v) = tangent_basis(&n.normalize());
        let quu = u.dot(&(dq * u));
        let quv = u.dot(&(dq * v));
        let qvv = v.dot(&(dq * v));
        let mut dirs: Vec<Vector3<f64>> = real_quadratic_roots(quu, 2.0 * quv, qvv)
            .into_iter()
            .map(|t| u * t + v)
            .collect();
        if quu.abs() < 1e-14 * (quv.abs() + qvv.abs()) {
            dirs.push(u);
        }
        for d in dirs {
            let q12 = d.dot(&(eq.m12 * d));
            if q12 <= 0.0 {
                continue;
            }
            let mut l = d * (eq.a12 / q12).sqrt();
            if l.x < 0.0 {
                l = -l;
            }
            if l.iter().all(|&c| c > 0.0) {
                out.push(l);
            }
        }
    }
    out
}

/// The pose that puts the world points at depths `l` along the bearings `y`: the rotation from the
/// triangles' edge frames (projected onto SO(3)), the translation from the first point.
fn pose_from_depths(
    y: &[Vector3<f64>; 3],
    x: &[Vector3<f64>; 3],
    l: &Vector3<f64>,
) -> Option<Rigid3> {
    let c = [y[0] * l.x, y[1] * l.y, y[2] * l.z];
    let yc = Matrix3::from_columns(&[
        c[0] - c[1],
        c[0] - c[2],
        (c[0] - c[1]).cross(&(c[0] - c[2])),
    ]);
    let xw = Matrix3::from_columns(&[
        x[0] - x[1],
        x[0] - x[2],
        (x[0] - x[1]).cross(&(x[0] - x[2])),
    ]);
    let r = yc * xw.try_inverse()?;
    let svd = r.svd(true, true);
    let rot = svd.u? * svd.v_t?;
    if rot.determinant() < 0.0 || !rot.iter().all(|v| v.is_finite()) {
        return None;
    }
    let q = UnitQuaternion::from_matrix(&rot);
    Some(Rigid3::new(q, c[0] - q * x[0]))
}

/// Lambda Twist P3P (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective
/// Three Point (P3P) Solver", ECCV 2018): all camera poses (cam_from_world) such that the world
/// points lie on the three bearing rays. Bearings need not be normalised. Returns up to four poses.
///
/// The depths λ solve three quadratic equations (`DepthEquations`); two of their differences
/// span a pencil of conics, one of which is degenerate (a root γ of a cubic) and factors into two
/// planes; on each plane a quadratic gives the depths, which Newton steps polish. The pose then
/// follows from the two triangles (camera frame, world frame).
pub fn p3p(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> Vec<Rigid3> {
    let y = bearings.map(|b| b.normalize());
    let Some(eq) = DepthEquations::new(&y, points) else {
        return Vec::new();
    };
    let (d1, d2) = eq.conics();
    let mut poses: Vec<Rigid3> = Vec::new();
    for gamma in degenerate_conic_roots(&d1, &d2) {
        for l in depths_on_planes(&eq, &d1, &d2, gamma) {
            let Some(pose) = eq.polish(l).and_then(|l| pose_from_depths(&y, points, &l)) else {
                continue;
            };
            let t = pose.translation;
            let dup = poses.iter().any(|p| {
                p.rotation.angle_to(&pose.rotation) < 1e-9
                    && (p.translation - t).norm() < 1e-9 * (1.0 + t.norm())
            });
            if !dup {
                poses.push(pose);
            }
        }
    }
    poses
}

/// Options of [`estimate_absolute_pose`].
#[derive(Debug, Clone, Copy)]
pub struct AbsolutePoseOptions {
    /// Inlier threshold on the angular error (radians), e.g. 12 px / focal length.
    pub max_angular_error: f64,
    /// RANSAC stops once this confidence of having seen an all-inlier sample is reached.
    pub confidence: f64,
    /// Fewest RANSAC iterations, whatever the confidence says.
    pub min_iterations: usize,
    /// Most RANSAC iterations.
    pub max_iterations: usize,
}

impl Default for AbsolutePoseOptions {
    fn default() -> Self {
        Self {
            max_angular_error: 12.0 / 500.0,
            confidence: 0.9999,
            min_iterations: 30,
            max_iterations: 2000,
        }
    }
}

/// A pose and its inliers.
#[derive(Debug, Clone)]
pub struct AbsolutePoseResult {
    /// cam_from_world.
    pub pose: Rigid3,
    /// One flag per correspondence.
    pub inliers: Vec<bool>,
    /// Number of `true` flags.
    pub num_inliers: usize,
}

fn inlier_flags(pose: &Rigid3, data: &[BearingPoint], thr: f64) -> Vec<bool> {
    data.iter()
        .map(|d| angular_error(&d.bearing, &pose.transform_point(&d.point)) < thr)
        .collect()
}

/// One 2D-3D correspondence: a unit bearing in the camera and the world point it sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BearingPoint {
    /// Unit ray in the camera.
    pub bearing: Vector3<f64>,
    /// The world point.
    pub point: Vector3<f64>,
}

/// P3P as an [`Estimator`] for [`LoRansac`]: minimal samples of three correspondences, the squared
/// angular error (radians²) as residual, and as local optimisation [`refine_pose`] from the
/// hypothesis on its inliers (10 iterations, Cauchy scale `max_angular_error`).
#[derive(Debug, Clone, Copy)]
pub struct AbsolutePoseEstimator {
    /// Inlier threshold on the angular error (radians); also the refinement's loss scale.
    pub max_angular_error: f64,
}

impl Estimator for AbsolutePoseEstimator {
    type Datum = BearingPoint;
    type Model = Rigid3;

    fn min_samples(&self) -> usize {
        3
    }

    fn estimate(&self, samples: &[BearingPoint]) -> Vec<Rigid3> {
        // Only minimal samples have a closed form; larger sets are fitted by `refine`.
        let Ok(s) = <&[BearingPoint; 3]>::try_from(samples) else {
            return Vec::new();
        };
        p3p(&s.map(|d| d.bearing), &s.map(|d| d.point))
    }

    fn residual(&self, pose: &Rigid3, d: &BearingPoint) -> f64 {
        angular_error(&d.bearing, &pose.transform_point(&d.point)).powi(2)
    }

    fn is_valid(&self, d: &BearingPoint) -> bool {
        d.bearing
            .iter()
            .chain(d.point.iter())
            .all(|v| v.is_finite())
    }

    fn min_nonminimal_samples(&self) -> usize {
        6
    }

    fn refine(&self, pose: &Rigid3, inliers: &[BearingPoint]) -> Vec<Rigid3> {
        let (b, p): (Vec<_>, Vec<_>) = inliers.iter().map(|d| (d.bearing, d.point)).unzip();
        vec![refine_pose(pose, &b, &p, self.max_angular_error, 10)]
    }
}

/// Most rounds of [`converge_on_inliers`] (a cap: it ends as soon as the inlier set repeats).
const MAX_INLIER_ROUNDS: usize = 10;
/// Levenberg-Marquardt iterations per round: enough to converge (it stops once no step helps).
const REFINE_ITERATIONS: usize = 50;

/// Refines `pose` on its inliers, re-selects the inliers under the refined pose and repeats until
/// the inlier set stops changing: the result is the fixed point of the inlier set, not the winning
/// hypothesis, so that two random streams that find the same inliers register the same pose.
fn converge_on_inliers(mut pose: Rigid3, data: &[BearingPoint], thr: f64) -> (Rigid3, Vec<bool>) {
    let mut flags = inlier_flags(&pose, data, thr);
    for _ in 0..MAX_INLIER_ROUNDS {
        let (b, p): (Vec<_>, Vec<_>) = data
            .iter()
            .zip(&flags)
            .filter(|(_, &f)| f)
            .map(|(d, _)| (d.bearing, d.point))
            .unzip();
        if b.len() < 4 {
            break;
        }
        pose = refine_pose(&pose, &b, &p, thr, REFINE_ITERATIONS);
        let next = inlier_flags(&pose, data, thr);
        if next == flags {
            break;
        }
        flags = next;
    }
    let flags = inlier_flags(&pose, data, thr);
    (pose, flags)
}

/// LO-RANSAC over P3P ([`AbsolutePoseEstimator`] in [`LoRansac`], seeded from `rng`), then the
/// best pose refined with its inlier set to a fixed point. None when fewer than four
/// correspondences, non-finite data or no hypothesis. Bearings must be unit vectors.
pub fn estimate_absolute_pose(
    bearings: &[Vector3<f64>],
    points: &[Vector3<f64>],
    options: &AbsolutePoseOptions,
    rng: &mut ChaCha8Rng,
) -> Option<AbsolutePoseResult> {
    let n = bearings.len();
    if n < 4 || points.len() != n {
        return None;
    }
    let thr = options.max_angular_error;
    let data: Vec<BearingPoint> = bearings
        .iter()
        .zip(points)
        .map(|(&bearing, &point)| BearingPoint { bearing, point })
        .collect();
    let ransac = LoRansac::new(
        AbsolutePoseEstimator {
            max_angular_error: thr,
        },
        RansacOptions {
            max_error: thr,
            confidence: options.confidence,
            min_iterations: options.min_iterations,
            max_iterations: options.max_iterations,
            // One refinement per new best model; the fixed point below does the rest.
            local_iterations: 1,
            seed: rng.random(),
            sprt: false,
            ..Default::default()
        },
    );
    let best = ransac.run(&data).ok()?.model;
    let (pose, inliers) = converge_on_inliers(best, &data, thr);
    let num_inliers = inliers.iter().filter(|&&f| f).count();
    Some(AbsolutePoseResult {
        pose,
        inliers,
        num_inliers,
    })
}

/// Levenberg-Marquardt refinement of a pose on tangent-plane residuals with a Cauchy loss of scale
/// `loss_scale` (radians). Returns the input pose when no step improves the cost.
pub fn refine_pose(
    pose: &Rigid3,
    bearings: &[Vector3<f64>],
    points: &[Vector3<f64>],
    loss_scale: f64,
    iterations: usize,
) -> Rigid3 {
    let s2 = loss_scale * loss_scale;
    let cost = |p: &Rigid3| -> f64 {
        bearings
            .iter()
            .zip(points)
            .map(|(b, x)| {
                let e = angular_error(b, &p.transform_point(x));
                s2 * (1.0 + e * e / s2).ln()
            })
            .sum()
    };
    let mut current = *pose;
    let mut current_cost = cost(&current);
    let mut mu = 1e-4;
    for _ in 0..iterations {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for (b, x) in bearings.iter().zip(points) {
            let rx = current.rotation * x;
            let p = rx + current.translation;
            let d = b.dot(&p);
            if d <= 0.0 {
                continue;
            }
            let (u, v) = tangent_basis(b);
            let r = nalgebra::Vector2::new(u.dot(&p) / d, v.dot(&p) / d);
            let jp = nalgebra::Matrix2x3::from_rows(&[
                (u.transpose() - b.transpose() * r.x) / d,
                (v.transpose() - b.transpose() * r.y) / d,
            ]);
            // Left perturbation: p = exp(ω) R x + t + δt → dp/dω = -[Rx]×, dp/dδt = I.
            let mut j = nalgebra::Matrix2x6::<f64>::zeros();
            j.fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&(jp * -rx.cross_matrix()));
            j.fixed_view_mut::<2, 3>(0, 3).copy_from(&jp);
            let w = 1.0 / (1.0 + r.norm_squared() / s2); // IRLS weight of the Cauchy loss
            h += j.transpose() * j * w;
            g += j.transpose() * r * w;
        }
        let mut improved = false;
        for _ in 0..6 {
            let mut hd = h;
            for k in 0..6 {
                hd[(k, k)] += mu * (1.0 + h[(k, k)]);
            }
            let Some(ch) = hd.cholesky() else {
                mu *= 10.0;
                continue;
            };
            let step = ch.solve(&(-g));
            let w = Vector3::new(step[0], step[1], step[2]);
            let dt = Vector3::new(step[3], step[4], step[5]);
            let dq = UnitQuaternion::from_scaled_axis(w);
            let cand = Rigid3::new(dq * current.rotation, current.translation + dt);
            let c = cost(&cand);
            if c < current_cost {
                let small = step.norm() < 1e-12;
                current = cand;
                current_cost = c;
                mu = (mu * 0.3).max(1e-12);
                improved = !small;
                break;
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
    }
    current
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn random_problem(
        rng: &mut ChaCha8Rng,
        n: usize,
    ) -> (Rigid3, Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        let translation = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let rotation = UnitQuaternion::from_euler_angles(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-3.0..3.0),
        );
        let pose = Rigid3::new(rotation, translation);
        let mut bs = Vec::new();
        let mut xs = Vec::new();
        while bs.len() < n {
            // Points in camera frame in a wide (fisheye) cone, including beyond 90°.
            let dir = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..1.0),
            );
            if dir.norm() < 0.1 {
                continue;
            }
            let depth = rng.random_range(1.0..8.0);
            let pc = dir.normalize() * depth;
            bs.push(pc.normalize());
            xs.push(pose.inverse().transform_point(&pc));
        }
        (pose, bs, xs)
    }

    #[test]
    fn p3p_recovers_exact_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut worst: f64 = 0.0;
        for _ in 0..200 {
            let (pose, bs, xs) = random_problem(&mut rng, 3);
            let sols = p3p(&[bs[0], bs[1], bs[2]], &[xs[0], xs[1], xs[2]]);
            assert!(!sols.is_empty() && sols.len() <= 4);
            let err = sols
                .iter()
                .map(|s| {
                    s.rotation.angle_to(&pose.rotation) + (s.translation - pose.translation).norm()
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(err);
        }
        assert!(worst < 1e-6, "worst error {worst}");
    }

    #[test]
    fn ransac_with_outliers_and_refinement() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (pose, mut bs, xs) = random_problem(&mut rng, 200);
        // 40 % outliers: random bearings.
        for b in bs.iter_mut().take(80) {
            *b = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                1.0,
            )
            .normalize();
        }
        let opts = AbsolutePoseOptions {
            max_angular_error: 1e-3,
            ..Default::default()
        };
        let mut rng2 = ChaCha8Rng::seed_from_u64(3);
        let res = estimate_absolute_pose(&bs, &xs, &opts, &mut rng2).unwrap();
        assert!(res.pose.rotation.angle_to(&pose.rotation) < 1e-8);
        assert!((res.pose.translation - pose.translation).norm() < 1e-8);
        assert!(res.num_inliers >= 120);
        assert!(res.inliers[80..].iter().all(|&f| f));
        // Deterministic: same seed, same pose.
        let mut rng3 = ChaCha8Rng::seed_from_u64(3);
        let res2 = estimate_absolute_pose(&bs, &xs, &opts, &mut rng3).unwrap();
        assert_eq!(res.pose, res2.pose);
    }

    #[test]
    fn estimator_fits_minimal_samples_and_refines_from_the_hypothesis() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let (pose, bs, xs) = random_problem(&mut rng, 40);
        let data: Vec<BearingPoint> = bs
            .iter()
            .zip(&xs)
            .map(|(&bearing, &point)| BearingPoint { bearing, point })
            .collect();
        let est = AbsolutePoseEstimator {
            max_angular_error: 0.01,
        };
        // Minimal: one of the P3P solutions is the pose, with zero residuals.
        let models = est.estimate(&data[..3]);
        assert!(models
            .iter()
            .any(|m| data.iter().all(|d| est.residual(m, d) < 1e-18)));
        // Larger sets have no closed form here; local optimisation fits them through `refine`.
        assert!(est.estimate(&data).is_empty());
        let start = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.01, 0.0, -0.01) * pose.rotation,
            pose.translation + Vector3::new(0.02, 0.01, -0.02),
        );
        let refined = est.refine(&start, &data);
        assert_eq!(refined.len(), 1);
        assert!(refined[0].rotation.angle_to(&pose.rotation) < 1e-6);
        assert!(!est.is_valid(&BearingPoint {
            bearing: Vector3::new(f64::NAN, 0.0, 1.0),
            point: Vector3::zeros(),
        }));
        // Exact data: every correspondence an inlier, the exact pose.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let res = estimate_absolute_pose(&bs, &xs, &AbsolutePoseOptions::default(), &mut rng)
            .expect("pose");
        assert_eq!(res.num_inliers, 40);
        assert!(res.pose.rotation.angle_to(&pose.rotation) < 1e-9);
    }

    #[test]
    fn the_registered_pose_does_not_depend_on_the_random_stream() {
        // Noisy bearings (about 1 mrad) and 30 % outliers: different seeds win with different
        // hypotheses, but the inlier set's fixed point is one pose.
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (pose, mut bs, xs) = random_problem(&mut rng, 150);
        for (i, b) in bs.iter_mut().enumerate() {
            let noise = Vector3::new(
                rng.random_range(-1e-3..1e-3),
                rng.random_range(-1e-3..1e-3),
                rng.random_range(-1e-3..1e-3),
            );
            *b = if i % 10 < 3 {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    1.0,
                )
                .normalize()
            } else {
                (*b + noise).normalize()
            };
        }
        let opts = AbsolutePoseOptions {
            max_angular_error: 0.01,
            ..Default::default()
        };
        let runs: Vec<AbsolutePoseResult> = (0..6)
            .map(|seed| {
                estimate_absolute_pose(&bs, &xs, &opts, &mut ChaCha8Rng::seed_from_u64(seed))
                    .expect("pose")
            })
            .collect();
        for r in &runs {
            assert!(r.pose.rotation.angle_to(&pose.rotation) < 2e-3);
            assert_eq!(r.inliers, runs[0].inliers);
            assert!(r.pose.rotation.angle_to(&runs[0].pose.rotation) < 1e-9);
            assert!((r.pose.translation - runs[0].pose.translation).norm() < 1e-9);
        }
        assert!(runs[0].num_inliers >= 100);
    }

    #[test]
    fn refinement_converges_from_a_perturbed_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (pose, bs, xs) = random_problem(&mut rng, 50);
        let start = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.02, -0.01, 0.03) * pose.rotation,
            pose.translation + Vector3::new(0.05, -0.03, 0.02),
        );
        let r = refine_pose(&start, &bs, &xs, 0.01, 50);
        assert!(r.rotation.angle_to(&pose.rotation) < 1e-9);
        assert!((r.translation - pose.translation).norm() < 1e-9);
    }

    #[test]
    fn cubic_roots() {
        let mut r = real_cubic_roots(1.0, -6.0, 11.0, -6.0);
        r.sort_by(f64::total_cmp);
        for (a, b) in r.iter().zip([1.0, 2.0, 3.0]) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(real_cubic_roots(1.0, 0.0, 1.0, 0.0).len(), 1);
        assert_eq!(crate::ransac::required_iterations(1.0, 3, 0.99), 1);
        assert_eq!(crate::ransac::required_iterations(0.5, 3, 0.99), 35);
    }
}
