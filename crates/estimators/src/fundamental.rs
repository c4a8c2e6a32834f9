//! Fundamental matrices: seven-point (cubic in the pencil of the two-dimensional null space) and
//! eight-point least squares with rank-2 enforcement. The homogeneous versions take any 3-vectors
//! (pixels as `(u, v, 1)` or rays); the `_2d` version applies Hartley's normalisation to pixels.
//! [`FundamentalEstimator`] fits F to ray pairs, which models an unknown-focal camera whose
//! distortion has already been removed, and scores it with the angular epipolar error.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::essential::angular_epipolar_error_sq;
use crate::linalg::{
    epipolar_row, least_squares_null_vector_9, mat3_from_row_major, null_space_9, real_cubic_roots,
};
use crate::ransac::Estimator;
use crate::BearingPair;

/// All rank-2 matrices (one or three, Frobenius-normalised) with `x2ᵀ F x1 = 0` on seven pairs.
pub fn fundamental_seven_point(
    x1: &[Vector3<f64>; 7],
    x2: &[Vector3<f64>; 7],
) -> Vec<Matrix3<f64>> {
    let rows: Vec<[f64; 9]> = (0..7).map(|i| epipolar_row(&x1[i], &x2[i])).collect();
    let Some(v) = null_space_9(&rows) else {
        return Vec::new();
    };
    let f1 = mat3_from_row_major(&v[0]);
    let f2 = mat3_from_row_major(&v[1]);
    let d = f1 - f2;
    // det(F2 + a (F1 - F2)) is a cubic in a; four evaluations determine it exactly.
    let p = |a: f64| (f2 + d * a).determinant();
    let (p0, p1, pm1, p2) = (p(0.0), p(1.0), p(-1.0), p(2.0));
    let c0 = p0;
    let c2 = 0.5 * (p1 + pm1) - c0;
    let s = 0.5 * (p1 - pm1);
    let u = p2 - c0 - 4.0 * c2;
    let c3 = (u - 2.0 * s) / 6.0;
    let c1 = s - c3;
    real_cubic_roots(c3, c2, c1, c0)
        .into_iter()
        .filter_map(|a| {
            let f = f2 + d * a;
            let n = f.norm();
            (n > 0.0 && n.is_finite()).then(|| f / n)
        })
        .collect()
}

/// Least-squares fundamental matrix from eight or more pairs, rank 2 enforced.
pub fn fundamental_eight_point(x1: &[Vector3<f64>], x2: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    if x1.len() < 8 || x1.len() != x2.len() {
        return None;
    }
    let rows: Vec<[f64; 9]> = x1.iter().zip(x2).map(|(a, b)| epipolar_row(a, b)).collect();
    let v = least_squares_null_vector_9(&rows)?;
    enforce_rank2(&mat3_from_row_major(&v))
}

fn enforce_rank2(f: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = f.try_svd(true, true, f64::EPSILON, 200)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    let (imin, _) = s.argmin();
    s[imin] = 0.0;
    let out = u * Matrix3::from_diagonal(&s) * v_t;
    let n = out.norm();
    (n > 0.0 && n.is_finite()).then(|| out / n)
}

/// Similarity that moves the centroid to the origin and the mean distance to √2 (Hartley).
pub fn hartley_normalization(p: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if p.is_empty() {
        return None;
    }
    let c = p.iter().fold(Vector2::zeros(), |a, x| a + x) / p.len() as f64;
    let mean_dist = p.iter().map(|x| (x - c).norm()).sum::<f64>() / p.len() as f64;
    if !(mean_dist > 0.0 && mean_dist.is_finite()) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean_dist;
    Some(Matrix3::new(
        s,
        0.0,
        -s * c.x,
        0.0,
        s,
        -s * c.y,
        0.0,
        0.0,
        1.0,
    ))
}

/// Normalised eight-point fundamental matrix on pixel coordinates (`x2ᵀ F x1 = 0`, homogeneous).
pub fn fundamental_eight_point_2d(
    p1: &[Vector2<f64>],
    p2: &[Vector2<f64>],
) -> Option<Matrix3<f64>> {
    let (t1, t2, h1, h2) = hartley_normalized_pairs(p1, p2)?;
    let fn_ = fundamental_eight_point(&h1, &h2)?;
    unit_frobenius(t2.transpose() * fn_ * t1)
}

/// Both point sets Hartley-normalised and made homogeneous, with their normalising transforms
/// (`None` for sets of unequal length or a degenerate set).
pub(crate) fn hartley_normalized_pairs(
    p1: &[Vector2<f64>],
    p2: &[Vector2<f64>],
) -> Option<NormalizedPairs> {
    if p1.len() != p2.len() {
        return None;
    }
    let t1 = hartley_normalization(p1)?;
    let t2 = hartley_normalization(p2)?;
    let h1 = p1.iter().map(|p| t1 * p.push(1.0)).collect();
    let h2 = p2.iter().map(|p| t2 * p.push(1.0)).collect();
    Some((t1, t2, h1, h2))
}

/// The transforms T1, T2 and the normalised homogeneous points of [`hartley_normalized_pairs`].
pub(crate) type NormalizedPairs = (
    Matrix3<f64>,
    Matrix3<f64>,
    Vec<Vector3<f64>>,
    Vec<Vector3<f64>>,
);

/// `m` scaled to unit Frobenius norm (`None` for a zero or non-finite matrix).
pub(crate) fn unit_frobenius(m: Matrix3<f64>) -> Option<Matrix3<f64>> {
    let n = m.norm();
    (n > 0.0 && n.is_finite()).then(|| m / n)
}

/// Squared Sampson distance of a pixel correspondence to `f` (pixels²).
pub fn sampson_error_sq(f: &Matrix3<f64>, p1: &Vector2<f64>, p2: &Vector2<f64>) -> f64 {
    let x1 = p1.push(1.0);
    let x2 = p2.push(1.0);
    let fx1 = f * x1;
    let ftx2 = f.tr_mul(&x2);
    let c = x2.dot(&fx1);
    let d = fx1.x * fx1.x + fx1.y * fx1.y + ftx2.x * ftx2.x + ftx2.y * ftx2.y;
    if d == 0.0 {
        return f64::INFINITY;
    }
    c * c / d
}

/// [`Estimator`] for fundamental matrices on ray pairs (seven-point minimal, eight-point LO).
#[derive(Debug, Clone, Copy, Default)]
pub struct FundamentalEstimator;

impl Estimator for FundamentalEstimator {
    type Datum = BearingPair;
    type Model = Matrix3<f64>;

    fn min_samples(&self) -> usize {
        7
    }

    fn min_nonminimal_samples(&self) -> usize {
        8
    }

    fn estimate(&self, samples: &[BearingPair]) -> Vec<Matrix3<f64>> {
        if samples.len() < 7 {
            return Vec::new();
        }
        if samples.len() == 7 {
            let x1: [Vector3<f64>; 7] = std::array::from_fn(|i| samples[i].x1);
            let x2: [Vector3<f64>; 7] = std::array::from_fn(|i| samples[i].x2);
            return fundamental_seven_point(&x1, &x2);
        }
        let x1: Vec<_> = samples.iter().map(|s| s.x1).collect();
        let x2: Vec<_> = samples.iter().map(|s| s.x2).collect();
        fundamental_eight_point(&x1, &x2).into_iter().collect()
    }

    fn residual(&self, model: &Matrix3<f64>, d: &BearingPair) -> f64 {
        angular_epipolar_error_sq(model, &d.x1, &d.x2)
    }

    fn residuals(&self, model: &Matrix3<f64>, data: &[BearingPair], out: &mut [f64]) {
        crate::essential::EpipolarRows::new(model).errors_sq(data, out);
    }

    fn is_valid(&self, d: &BearingPair) -> bool {
        d.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::essential::tests::{essential_from_pose, synthetic_pair};

    fn intrinsics(f: f64, cx: f64, cy: f64) -> Matrix3<f64> {
        Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0)
    }

    #[test]
    fn seven_point_contains_true_fundamental() {
        for seed in 0..30 {
            let (r, t, pairs) = synthetic_pair(200 + seed, 7, false);
            let k1 = intrinsics(500.0, 320.0, 240.0);
            let k2 = intrinsics(700.0, 300.0, 260.0);
            let h1: [Vector3<f64>; 7] = std::array::from_fn(|i| {
                let p = k1 * pairs[i].x1;
                p / p.z
            });
            let h2: [Vector3<f64>; 7] = std::array::from_fn(|i| {
                let p = k2 * pairs[i].x2;
                p / p.z
            });
            let truth = k2.try_inverse().unwrap().transpose()
                * essential_from_pose(&r, &t)
                * k1.try_inverse().unwrap();
            let truth = truth / truth.norm();
            let sols = fundamental_seven_point(&h1, &h2);
            let best = sols
                .iter()
                .map(|f| (f - truth).norm().min((f + truth).norm()))
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-7, "seed {seed}: {best}");
        }
    }

    #[test]
    fn normalized_eight_point_on_pixels() {
        let (r, t, pairs) = synthetic_pair(9, 40, false);
        let k = intrinsics(600.0, 320.0, 240.0);
        let proj = |x: &Vector3<f64>| {
            let p = k * x;
            Vector2::new(p.x / p.z, p.y / p.z)
        };
        let p1: Vec<_> = pairs.iter().map(|p| proj(&p.x1)).collect();
        let p2: Vec<_> = pairs.iter().map(|p| proj(&p.x2)).collect();
        let f = fundamental_eight_point_2d(&p1, &p2).unwrap();
        let kinv = k.try_inverse().unwrap();
        let truth = kinv.transpose() * essential_from_pose(&r, &t) * kinv;
        let truth = truth / truth.norm();
        assert!((f - truth).norm().min((f + truth).norm()) < 1e-9);
        for (a, b) in p1.iter().zip(&p2) {
            assert!(sampson_error_sq(&f, a, b) < 1e-16);
        }
        // A point moved 2 px perpendicular to its epipolar line: the algebraic error becomes
        // 2 |l_xy|, and Sampson divides by the gradient norm over both images.
        let l = f * p1[0].push(1.0);
        let n = Vector2::new(l.x, l.y).normalize();
        let moved = p2[0] + n * 2.0;
        let lt = f.transpose() * moved.push(1.0);
        let g = Vector2::new(l.x, l.y).norm();
        let expected = 2.0 * g / (g * g + lt.x * lt.x + lt.y * lt.y).sqrt();
        let e = sampson_error_sq(&f, &p1[0], &moved).sqrt();
        assert!((e - expected).abs() < 1e-9 * expected, "{e} vs {expected}");
        assert!(e > 1.0 && e < 2.0);
        assert!(fundamental_eight_point_2d(&p1[..7], &p2[..7]).is_none());
        assert!(fundamental_eight_point_2d(&[p1[0]; 8], &[p2[0]; 8]).is_none());
    }
}
