//! Multi-view triangulation on unit bearing vectors (works for fisheye rays beyond 90°), with
//! cheirality and triangulation-angle checks.
//!
//! Poses are `cam_from_world` ([`Rigid3`]: x_cam = R x_world + t). The linear solution uses, per
//! view, the two planes through the ray (rows orthogonal to the bearing), then a few Gauss-Newton
//! steps minimise the tangent-plane (angular) error, which is what a calibrated camera measures.

use endosfm_geometry::Rigid3;
use nalgebra::{Matrix3, Matrix4, Vector2, Vector3};

use endosfm_estimators::tangent_basis;

/// Tangent-plane residual of point `p_cam` (camera frame) against unit bearing `b`:
/// (u·p, v·p) / (b·p), the tangent of the angular error along u and v. None when behind the ray.
pub fn tangent_residual(b: &Vector3<f64>, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
    let d = b.dot(p_cam);
    if d <= 1e-12 * p_cam.norm() {
        return None;
    }
    let (u, v) = tangent_basis(b);
    Some(Vector2::new(u.dot(p_cam) / d, v.dot(p_cam) / d))
}

/// The angle (radians) between a bearing and the ray to `p_cam`.
pub fn angular_error(b: &Vector3<f64>, p_cam: &Vector3<f64>) -> f64 {
    let n = p_cam.norm();
    if n == 0.0 {
        return std::f64::consts::PI;
    }
    (b.cross(p_cam).norm()).atan2(b.dot(p_cam))
}

/// The angle (radians) at `point` between the rays to the camera centres `c1` and `c2`.
pub fn triangulation_angle(c1: &Vector3<f64>, c2: &Vector3<f64>, point: &Vector3<f64>) -> f64 {
    let a = c1 - point;
    let b = c2 - point;
    a.cross(&b).norm().atan2(a.dot(&b))
}

/// Largest pairwise triangulation angle of a point seen from the given camera centres.
pub fn max_triangulation_angle(centers: &[Vector3<f64>], point: &Vector3<f64>) -> f64 {
    let mut best = 0.0f64;
    for i in 0..centers.len() {
        for j in i + 1..centers.len() {
            best = best.max(triangulation_angle(&centers[i], &centers[j], point));
        }
    }
    best
}

/// Whether some pair of the camera centres sees `point` under at least `min_angle` (radians);
/// stops at the first such pair (filters test every point, and most pass early).
pub fn any_angle_at_least(centers: &[Vector3<f64>], point: &Vector3<f64>, min_angle: f64) -> bool {
    for i in 0..centers.len() {
        for j in i + 1..centers.len() {
            if triangulation_angle(&centers[i], &centers[j], point) >= min_angle {
                return true;
            }
        }
    }
    false
}

/// Linear multi-view triangulation from bearings (`bearings[i]` in the frame of `poses[i]`).
/// Returns None with fewer than two views or a degenerate configuration. No cheirality check.
pub fn triangulate_linear(poses: &[Rigid3], bearings: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    if poses.len() < 2 || poses.len() != bearings.len() {
        return None;
    }
    // Normal equations of the stacked 2N x 4 system: A^T A is 4x4.
    let mut ata = Matrix4::<f64>::zeros();
    for (pose, b) in poses.iter().zip(bearings) {
        let r = pose.rotation.to_rotation_matrix();
        let t = pose.translation;
        let (u, v) = tangent_basis(&b.normalize());
        for n in [u, v] {
            let rn = r.matrix().transpose() * n;
            let row = nalgebra::RowVector4::new(rn.x, rn.y, rn.z, n.dot(&t));
            ata += row.transpose() * row;
        }
    }
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eig.eigenvectors.column(k);
    if h[3].abs() < 1e-12 * h.norm() {
        return None;
    }
    let x = Vector3::new(h[0], h[1], h[2]) / h[3];
    x.iter().all(|c| c.is_finite()).then_some(x)
}

/// Gauss-Newton refinement of a point on the tangent-plane residuals of all views. Views where
/// the point falls behind the ray are ignored; returns None if fewer than two remain.
pub fn refine_point(
    poses: &[Rigid3],
    bearings: &[Vector3<f64>],
    mut x: Vector3<f64>,
    iterations: usize,
) -> Option<Vector3<f64>> {
    for _ in 0..iterations {
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        let mut used = 0;
        for (pose, b) in poses.iter().zip(bearings) {
            let p = pose.transform_point(&x);
            let d = b.dot(&p);
            if d <= 0.0 {
                continue;
            }
            let (u, v) = tangent_basis(b);
            let r = Vector2::new(u.dot(&p) / d, v.dot(&p) / d);
            // d r / d p
            let jp = nalgebra::Matrix2x3::from_rows(&[
                (u.transpose() - b.transpose() * r.x) / d,
                (v.transpose() - b.transpose() * r.y) / d,
            ]);
            let j = jp * pose.rotation.to_rotation_matrix().matrix();
            h += j.transpose() * j;
            g += j.transpose() * r;
            used += 1;
        }
        if used < 2 {
            return None;
        }
        let step = h.cholesky()?.solve(&(-g));
        x += step;
        if step.norm() <= 1e-12 * x.norm().max(1e-12) {
            break;
        }
    }
    Some(x)
}

/// Thresholds for accepting a triangulated point.
#[derive(Debug, Clone, Copy)]
pub struct TriangulationChecks {
    /// Minimum of the largest pairwise triangulation angle (radians).
    pub min_angle: f64,
    /// Maximum angular error (radians) in any view.
    pub max_angular_error: f64,
}

/// Triangulates from two or more views and checks cheirality (in front of every ray), the
/// triangulation angle and the angular error. Returns the point or None.
pub fn triangulate_checked(
    poses: &[Rigid3],
    bearings: &[Vector3<f64>],
    checks: &TriangulationChecks,
) -> Option<Vector3<f64>> {
    let x0 = triangulate_linear(poses, bearings)?;
    let x = refine_point(poses, bearings, x0, 5).unwrap_or(x0);
    let mut centers = Vec::with_capacity(poses.len());
    for (pose, b) in poses.iter().zip(bearings) {
        let p = pose.transform_point(&x);
        if b.dot(&p) <= 0.0 || angular_error(b, &p) > checks.max_angular_error {
            return None;
        }
        centers.push(pose.center());
    }
    (max_triangulation_angle(&centers, &x) >= checks.min_angle).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn poses() -> Vec<Rigid3> {
        (0..4)
            .map(|i| {
                let f = i as f64;
                Rigid3::new(
                    UnitQuaternion::from_euler_angles(0.05 * f, -0.1 * f, 0.02 * f),
                    Vector3::new(0.3 * f, -0.1 * f, 0.2 * f),
                )
            })
            .collect()
    }

    fn bearings(poses: &[Rigid3], x: &Vector3<f64>) -> Vec<Vector3<f64>> {
        poses
            .iter()
            .map(|p| p.transform_point(x).normalize())
            .collect()
    }

    #[test]
    fn exact_bearings_give_the_exact_point() {
        let ps = poses();
        let x = Vector3::new(0.4, -0.3, 5.0);
        let bs = bearings(&ps, &x);
        let lin = triangulate_linear(&ps, &bs).unwrap();
        assert!((lin - x).norm() < 1e-9, "{lin} vs {x}");
        let checks = TriangulationChecks {
            min_angle: 1f64.to_radians(),
            max_angular_error: 1e-6,
        };
        let t = triangulate_checked(&ps, &bs, &checks).unwrap();
        assert!((t - x).norm() < 1e-10);
    }

    #[test]
    fn point_behind_the_cameras_is_rejected() {
        let ps = poses();
        let x = Vector3::new(0.4, -0.3, 5.0);
        // Flip every bearing: the same lines, but the point is behind all rays.
        let bs: Vec<_> = bearings(&ps, &x).into_iter().map(|b| -b).collect();
        let checks = TriangulationChecks {
            min_angle: 0.0,
            max_angular_error: 0.1,
        };
        assert!(triangulate_checked(&ps, &bs, &checks).is_none());
    }

    #[test]
    fn small_angle_is_rejected_and_angle_is_exact() {
        let c1 = Vector3::new(-1.0, 0.0, 0.0);
        let c2 = Vector3::new(1.0, 0.0, 0.0);
        let p = Vector3::new(0.0, 0.0, 1.0);
        assert!((triangulation_angle(&c1, &c2, &p) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let ps = poses();
        let x = Vector3::new(0.0, 0.0, 1e4);
        let bs = bearings(&ps, &x);
        let checks = TriangulationChecks {
            min_angle: 1.5f64.to_radians(),
            max_angular_error: 0.01,
        };
        assert!(triangulate_checked(&ps, &bs, &checks).is_none());
    }

    #[test]
    fn refinement_reduces_noise_error() {
        let ps = poses();
        let x = Vector3::new(-0.2, 0.5, 4.0);
        let mut bs = bearings(&ps, &x);
        // Deterministic perturbation of 1e-3 rad.
        for (i, b) in bs.iter_mut().enumerate() {
            let (u, v) = tangent_basis(b);
            let s = if i % 2 == 0 { 1.0 } else { -1.0 };
            *b = (*b + 1e-3 * (s * u + 0.5 * v)).normalize();
        }
        let lin = triangulate_linear(&ps, &bs).unwrap();
        let refined = refine_point(&ps, &bs, lin, 10).unwrap();
        let cost = |p: &Vector3<f64>| -> f64 {
            ps.iter()
                .zip(&bs)
                .map(|(pose, b)| {
                    tangent_residual(b, &pose.transform_point(p))
                        .unwrap()
                        .norm_squared()
                })
                .sum()
        };
        assert!(cost(&refined) <= cost(&lin) + 1e-15);
        assert!((refined - x).norm() < 0.1);
        let r = tangent_residual(&Vector3::z(), &Vector3::new(0.1, 0.0, 1.0)).unwrap();
        assert!((r.norm() - 0.1).abs() < 1e-12);
        assert!(
            (angular_error(&Vector3::z(), &Vector3::new(1.0, 0.0, 1.0))
                - std::f64::consts::FRAC_PI_4)
                .abs()
                < 1e-12
        );
    }
}
