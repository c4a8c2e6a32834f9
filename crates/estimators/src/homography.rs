//! Homographies `x2 ∝ H x1` by direct linear transformation: four-point minimal and N-point least
//! squares on homogeneous 3-vectors, and a Hartley-normalised version for pixels.
//! [`HomographyEstimator`] works on rays, where a pure rotation is exactly `H = R` and a plane
//! gives `R + t nᵀ / d`, so it is valid for fisheye rays with z <= 0 too.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::fundamental::{hartley_normalized_pairs, unit_frobenius};
use crate::linalg::{least_squares_null_vector_9, mat3_from_row_major, null_space_9};
use crate::ransac::Estimator;
use crate::BearingPair;

/// Homography from four or more homogeneous correspondences (Frobenius-normalised).
/// `None` for fewer than four or degenerate (e.g. three collinear) points.
pub fn homography_dlt(x1: &[Vector3<f64>], x2: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    let n = x1.len();
    if n < 4 || n != x2.len() || !x1.iter().chain(x2).flatten().all(|v| v.is_finite()) {
        return None;
    }
    // Two independent rows of x2 × (H x1) = 0 per point: those of the two components other than
    // the largest |x2| component k (best conditioned).
    let mut rows: Vec<[f64; 9]> = Vec::with_capacity(2 * n);
    for (p, q) in x1.iter().zip(x2) {
        let (k, _) = q.iamax_full();
        for u in [(k + 1) % 3, (k + 2) % 3] {
            // Row of q_k (H x1)_u - q_u (H x1)_k = 0.
            let mut row = [0.0; 9];
            for j in 0..3 {
                row[3 * u + j] += q[k] * p[j];
                row[3 * k + j] -= q[u] * p[j];
            }
            rows.push(row);
        }
    }
    let v = if n == 4 {
        null_space_9(&rows)?.into_iter().next()?
    } else {
        least_squares_null_vector_9(&rows)?
    };
    let h = mat3_from_row_major(&v);
    let norm = h.norm();
    (norm > 0.0 && h.iter().all(|v| v.is_finite())).then(|| h / norm)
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
    let y = h * x1;
    let ny = y.norm_squared();
    let nx = x2.norm_squared();
    if ny == 0.0 || nx == 0.0 {
        return f64::INFINITY;
    }
    y.cross(x2).norm_squared() / (ny * nx)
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
        let x1: Vec<_> = samples.iter().map(|s| s.x1).collect();
        let x2: Vec<_> = samples.iter().map(|s| s.x2).collect();
        homography_dlt(&x1, &x2).into_iter().collect()
    }

    fn residual(&self, h: &Matrix3<f64>, d: &BearingPair) -> f64 {
        angular_transfer_error_sq(h, &d.x1, &d.x2)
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
