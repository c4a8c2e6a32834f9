//! Homographies `x2 ∝ H x1` by direct linear transformation: four-point minimal and N-point least
//! squares on homogeneous 3-vectors, and a Hartley-normalised version for pixels.
//! [`HomographyEstimator`] works on rays, where a pure rotation is exactly `H = R` and a plane
//! gives `R + t nᵀ / d`, so it is valid for fisheye rays with z <= 0 too.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::fundamental::{hartley_normalized_pairs, unit_frobenius};
#[cfg(target_arch = "x86_64")]
use crate::linalg::ray_lanes;
use crate::linalg::{
    four_at_a_time, least_squares_null_vector_9, mat3_from_row_major, null_space_9, FourLaneKernel,
};
use crate::ransac::Estimator;
use crate::BearingPair;

/// Homography from four or more homogeneous correspondences (Frobenius-normalised).
/// `None` for fewer than four or degenerate (e.g. three collinear) points.
pub fn homography_dlt(x1: &[Vector3<f64>], x2: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    let n = x1.len();
    if n < 4 || n != x2.len() || !x1.iter().chain(x2).flatten().all(|v| v.is_finite()) {
        return None;
    }
    let v = if n == 4 {
        // Every minimal sample: the eight rows on the stack.
        let mut rows = [[0.0f64; 9]; 8];
        for (slot, row) in rows.iter_mut().zip(dlt_rows(x1, x2)) {
            *slot = row;
        }
        null_space_9(&rows)?.into_iter().next()?
    } else {
        least_squares_null_vector_9(&dlt_rows(x1, x2).collect::<Vec<_>>())?
    };
    let h = mat3_from_row_major(&v);
    let norm = h.norm();
    (norm > 0.0 && h.iter().all(|v| v.is_finite())).then(|| h / norm)
}

/// Two independent rows of `x2 × (H x1) = 0` per point: those of the two components other than
/// the largest |x2| component k (best conditioned).
fn dlt_rows<'a>(
    x1: &'a [Vector3<f64>],
    x2: &'a [Vector3<f64>],
) -> impl Iterator<Item = [f64; 9]> + 'a {
    x1.iter().zip(x2).flat_map(|(p, q)| {
        let (k, _) = q.iamax_full();
        [(k + 1) % 3, (k + 2) % 3].map(|u| {
            // Row of q_k (H x1)_u - q_u (H x1)_k = 0.
            let mut row = [0.0; 9];
            for j in 0..3 {
                row[3 * u + j] += q[k] * p[j];
                row[3 * k + j] -= q[u] * p[j];
            }
            row
        })
    })
}

/// Normalised DLT on pixel coordinates.
pub fn homography_dlt_2d(p1: &[Vector2<f64>], p2: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let (t1, t2, h1, h2) = hartley_normalized_pairs(p1, p2)?;
    let hn = homography_dlt(&h1, &h2)?;
    unit_frobenius(t2.try_inverse()? * hn * t1)
}

/// Squared sine of the angle between ray `x2` and the mapped ray `H x1` (both directions allowed:
/// a homography is defined up to sign).
pub fn angular_transfer_error_sq(h: &Matrix3<f64>, x1: &Vector3<f64>, x2: &Vector3<f64>) -> f64 {
    TransferRows::new(h).error_sq([x1[0], x1[1], x1[2]], [x2[0], x2[1], x2[2]])
}

/// A homography's entries, for evaluating the angular transfer error of many ray pairs.
#[derive(Debug, Clone, Copy)]
struct TransferRows {
    h: [[f64; 3]; 3],
}

impl TransferRows {
    fn new(h: &Matrix3<f64>) -> Self {
        Self {
            h: std::array::from_fn(|r| std::array::from_fn(|c| h[(r, c)])),
        }
    }

    /// Written out in the order nalgebra evaluates `h * x1`, the norms and the cross product
    /// (each sum left to right), so that the batched lanes give the same values bit for bit.
    #[inline(always)]
    fn error_sq(&self, x1: [f64; 3], x2: [f64; 3]) -> f64 {
        let h = &self.h;
        let y: [f64; 3] =
            std::array::from_fn(|r| h[r][0] * x1[0] + h[r][1] * x1[1] + h[r][2] * x1[2]);
        let ny = y[0] * y[0] + y[1] * y[1] + y[2] * y[2];
        let nx = x2[0] * x2[0] + x2[1] * x2[1] + x2[2] * x2[2];
        if ny == 0.0 || nx == 0.0 {
            return f64::INFINITY;
        }
        let c = [
            y[1] * x2[2] - y[2] * x2[1],
            y[2] * x2[0] - y[0] * x2[2],
            y[0] * x2[1] - y[1] * x2[0],
        ];
        (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) / (ny * nx)
    }

    /// [`Self::error_sq`] of every pair of `data` into `out`: four at a time in AVX2 where the
    /// CPU has it (separate multiplies and adds, no fused multiply-add: the scalar values).
    fn errors_sq(&self, data: &[BearingPair], out: &mut [f64]) {
        four_at_a_time(self, data, out);
    }

    /// The whole groups of four of [`Self::errors_sq`]; returns how many pairs it wrote.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn errors_sq_avx2(&self, data: &[BearingPair], out: &mut [f64]) -> usize {
        use std::arch::x86_64::*;
        let n = data.len().min(out.len()) / 4 * 4;
        let h: [[__m256d; 3]; 3] =
            std::array::from_fn(|r| std::array::from_fn(|c| _mm256_set1_pd(self.h[r][c])));
        let (zero, inf) = (_mm256_setzero_pd(), _mm256_set1_pd(f64::INFINITY));
        let (mul, add, sub) = (
            |a, b| _mm256_mul_pd(a, b),
            |a, b| _mm256_add_pd(a, b),
            |a, b| _mm256_sub_pd(a, b),
        );
        for k in (0..n).step_by(4) {
            let (x1, x2) = ray_lanes(&data[k..k + 4]);
            let y: [__m256d; 3] = std::array::from_fn(|r| {
                add(
                    add(mul(h[r][0], x1[0]), mul(h[r][1], x1[1])),
                    mul(h[r][2], x1[2]),
                )
            });
            let sq = |v: &[__m256d; 3]| add(add(mul(v[0], v[0]), mul(v[1], v[1])), mul(v[2], v[2]));
            let (ny, nx) = (sq(&y), sq(&x2));
            let c = [
                sub(mul(y[1], x2[2]), mul(y[2], x2[1])),
                sub(mul(y[2], x2[0]), mul(y[0], x2[2])),
                sub(mul(y[0], x2[1]), mul(y[1], x2[0])),
            ];
            let r = _mm256_div_pd(sq(&c), mul(ny, nx));
            let degenerate = _mm256_or_pd(
                _mm256_cmp_pd::<_CMP_EQ_OQ>(ny, zero),
                _mm256_cmp_pd::<_CMP_EQ_OQ>(nx, zero),
            );
            _mm256_storeu_pd(
                out[k..k + 4].as_mut_ptr(),
                _mm256_blendv_pd(r, inf, degenerate),
            );
        }
        n
    }
}

impl FourLaneKernel for TransferRows {
    fn value(&self, d: &BearingPair) -> f64 {
        self.error_sq([d.x1[0], d.x1[1], d.x1[2]], [d.x2[0], d.x2[1], d.x2[2]])
    }

    #[cfg(target_arch = "x86_64")]
    unsafe fn groups_avx2(&self, data: &[BearingPair], out: &mut [f64]) -> usize {
        // SAFETY: the caller guarantees AVX2.
        unsafe { self.errors_sq_avx2(data, out) }
    }
}

/// [`Estimator`] for homographies on ray pairs; residual [`angular_transfer_error_sq`].
#[derive(Debug, Clone, Copy, Default)]
pub struct HomographyEstimator;

impl Estimator for HomographyEstimator {
    type Datum = BearingPair;
    type Model = Matrix3<f64>;

    fn min_samples(&self) -> usize {
        4
    }

    fn estimate(&self, samples: &[BearingPair]) -> Vec<Matrix3<f64>> {
        if samples.len() == 4 {
            let x1: [Vector3<f64>; 4] = std::array::from_fn(|i| samples[i].x1);
            let x2: [Vector3<f64>; 4] = std::array::from_fn(|i| samples[i].x2);
            return homography_dlt(&x1, &x2).into_iter().collect();
        }
        let x1: Vec<_> = samples.iter().map(|s| s.x1).collect();
        let x2: Vec<_> = samples.iter().map(|s| s.x2).collect();
        homography_dlt(&x1, &x2).into_iter().collect()
    }

    fn residual(&self, h: &Matrix3<f64>, d: &BearingPair) -> f64 {
        angular_transfer_error_sq(h, &d.x1, &d.x2)
    }

    fn residuals(&self, h: &Matrix3<f64>, data: &[BearingPair], out: &mut [f64]) {
        TransferRows::new(h).errors_sq(data, out);
    }

    fn is_valid(&self, d: &BearingPair) -> bool {
        d.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn same_up_to_scale(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let a = a / a.norm();
        let b = b / b.norm();
        (a - b).norm().min((a + b).norm())
    }

    /// The error as nalgebra's operators compute it (the form before it was written out).
    fn nalgebra_transfer_error_sq(h: &Matrix3<f64>, x1: &Vector3<f64>, x2: &Vector3<f64>) -> f64 {
        let y = h * x1;
        let ny = y.norm_squared();
        let nx = x2.norm_squared();
        if ny == 0.0 || nx == 0.0 {
            return f64::INFINITY;
        }
        y.cross(x2).norm_squared() / (ny * nx)
    }

    #[test]
    fn batched_transfer_errors_equal_nalgebras_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for trial in 0..200 {
            let h = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let mut data: Vec<BearingPair> = (0..103)
                .map(|_| BearingPair {
                    x1: Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize(),
                    x2: Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize(),
                })
                .collect();
            // A zero ray: the infinite-error branch in a batched lane.
            data[5].x2 = Vector3::zeros();
            let mut out = vec![0.0; data.len()];
            HomographyEstimator.residuals(&h, &data, &mut out);
            for (d, &o) in data.iter().zip(&out) {
                let want = nalgebra_transfer_error_sq(&h, &d.x1, &d.x2);
                assert_eq!(o.to_bits(), want.to_bits(), "trial {trial}: {o} vs {want}");
                let scalar = angular_transfer_error_sq(&h, &d.x1, &d.x2);
                assert_eq!(scalar.to_bits(), want.to_bits());
            }
            assert!(out[5].is_infinite());
        }
    }

    #[test]
    fn four_point_exact_on_rays_and_pixels() {
        let r = UnitQuaternion::from_euler_angles(0.1, 0.3, -0.2);
        let t = Vector3::new(0.2, -0.1, 0.05);
        let n = Vector3::new(0.1, -0.2, 1.0).normalize();
        let d = 3.0;
        let truth = r.to_rotation_matrix().into_inner() + t * n.transpose() / d;
        // Points on the plane nᵀ X = d, including rays beyond 90° (z < 0 in camera 2 is fine).
        let pts = [
            Vector3::new(0.3, 0.2, 0.0),
            Vector3::new(-1.0, 0.5, 0.0),
            Vector3::new(0.7, -0.9, 0.0),
            Vector3::new(-0.4, -0.6, 0.0),
            Vector3::new(2.0, 1.0, 0.0),
        ]
        .map(|p| {
            let z = (d - n.x * p.x - n.y * p.y) / n.z;
            Vector3::new(p.x, p.y, z)
        });
        let x1: Vec<_> = pts.iter().map(|p| p.normalize()).collect();
        let x2: Vec<_> = pts.iter().map(|p| (r * p + t).normalize()).collect();
        let h = homography_dlt(&x1[..4], &x2[..4]).unwrap();
        assert!(same_up_to_scale(&h, &truth) < 1e-10);
        assert!(angular_transfer_error_sq(&h, &x1[4], &x2[4]) < 1e-20);

        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let pix = |x: &Vector3<f64>| {
            let p = k * x;
            Vector2::new(p.x / p.z, p.y / p.z)
        };
        let p1: Vec<_> = x1.iter().map(pix).collect();
        let p2: Vec<_> = x2.iter().map(pix).collect();
        let hp = homography_dlt_2d(&p1, &p2).unwrap();
        let truth_pix = k * truth * k.try_inverse().unwrap();
        assert!(same_up_to_scale(&hp, &truth_pix) < 1e-10);
    }

    #[test]
    fn degenerate_is_none() {
        let x = [Vector3::new(0.0, 0.0, 1.0); 4];
        assert!(homography_dlt(&x, &x).is_none());
        // Three of four collinear.
        let c = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 0.0, 1.0),
            Vector3::new(2.0, 0.0, 1.0),
            Vector3::new(0.0, 1.0, 1.0),
        ];
        assert!(homography_dlt(&c, &c).is_none());
        assert!(homography_dlt(&c[..3], &c[..3]).is_none());
    }
}
