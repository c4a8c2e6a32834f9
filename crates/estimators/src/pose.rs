use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::BearingPair;

/// A relative pose `cam2_from_cam1`: `x2 = rotation * x1 + translation` (translation unit length
/// when it comes from an essential matrix).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePose {
    /// Rotation from camera 1 to camera 2.
    pub rotation: UnitQuaternion<f64>,
    /// Translation: camera 1's centre seen from camera 2 (`t = -R c2` with `c2` the centre of
    /// camera 2 in camera 1's frame).
    pub translation: Vector3<f64>,
}

impl RelativePose {
    /// The essential matrix `[t]× R` of this pose.
    pub fn essential(&self) -> Matrix3<f64> {
        crate::linalg::skew(&self.translation) * self.rotation.to_rotation_matrix().into_inner()
    }
}

/// The four (R, t) candidates of an essential matrix, `t` of unit length.
/// `None` when `e` is not finite or its SVD fails.
pub fn decompose_essential(e: &Matrix3<f64>) -> Option<[(Rotation3<f64>, Vector3<f64>); 4]> {
    if !e.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = e.try_svd(true, true, f64::EPSILON, 200)?;
    let (mut u, mut v_t) = (svd.u?, svd.v_t?);
    // Order singular values descending so that the third column of U is the epipole direction.
    let s = svd.singular_values;
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
    if idx != [0, 1, 2] {
        let u0 = u;
        let v0 = v_t;
        for (k, &i) in idx.iter().enumerate() {
            u.set_column(k, &u0.column(i));
            v_t.set_row(k, &v0.row(i));
        }
    }
    if u.determinant() < 0.0 {
        u = -u;
    }
    if v_t.determinant() < 0.0 {
        v_t = -v_t;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = Rotation3::from_matrix_unchecked(u * w * v_t);
    let r2 = Rotation3::from_matrix_unchecked(u * w.transpose() * v_t);
    let t: Vector3<f64> = u.column(2).into_owned().normalize();
    Some([(r1, t), (r1, -t), (r2, t), (r2, -t)])
}

/// Depths `(λ1, λ2)` along the two rays of the point closest to both (midpoint triangulation):
/// `λ1 R x1 + t ≈ λ2 x2`. `None` for (nearly) parallel rays, which carry no depth.
pub fn triangulate_depths(
    rotation: &Rotation3<f64>,
    translation: &Vector3<f64>,
    x1: &Vector3<f64>,
    x2: &Vector3<f64>,
) -> Option<(f64, f64)> {
    let a = rotation * x1;
    let b = *x2;
    let aa = a.dot(&a);
    let bb = b.dot(&b);
    let ab = a.dot(&b);
    let det = aa * bb - ab * ab;
    if det <= 1e-12 * aa * bb {
        return None;
    }
    let ra = -a.dot(translation);
    let rb = b.dot(translation);
    let l1 = (bb * ra + ab * rb) / det;
    let l2 = (ab * ra + aa * rb) / det;
    Some((l1, l2))
}

/// The decomposition of `e` that puts the most correspondences in front of both cameras, with that
/// count. `None` if `e` is degenerate or no correspondence triangulates in front.
///
/// Relative pose from an essential matrix: the four-fold decomposition and the cheirality test on
/// rays (depth along each ray must be positive, which also holds for fisheye rays with z <= 0).
pub fn relative_pose_from_essential(
    e: &Matrix3<f64>,
    pairs: &[BearingPair],
) -> Option<(RelativePose, usize)> {
    let candidates = decompose_essential(e)?;
    let mut best: Option<(usize, usize)> = None;
    for (k, (r, t)) in candidates.iter().enumerate() {
        let count = pairs
            .iter()
            .filter(|p| {
                matches!(triangulate_depths(r, t, &p.x1, &p.x2), Some((l1, l2)) if l1 > 0.0 && l2 > 0.0)
            })
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((k, count));
        }
    }
    let (k, count) = best?;
    if count == 0 {
        return None;
    }
    let (r, t) = candidates[k];
    Some((
        RelativePose {
            rotation: UnitQuaternion::from_rotation_matrix(&r),
            translation: t,
        },
        count,
    ))
}

/// Refines a relative pose by Levenberg-Marquardt on the angular epipolar errors of `pairs`
/// (rotation on SO(3), translation on the unit sphere). With `loss_scale = Some(s)` the errors go
/// through a Cauchy loss of scale `s` (radians), so that outliers that slipped under the RANSAC
/// threshold barely pull; `None` is plain least squares. Returns the refined pose and its final
/// cost; the input pose when there are fewer than six pairs.
pub fn refine_relative_pose(
    pose: &RelativePose,
    pairs: &[BearingPair],
    iterations: usize,
    loss_scale: Option<f64>,
) -> (RelativePose, f64) {
    let rho = |r2: f64| match loss_scale {
        Some(s) => s * s * (r2 / (s * s)).ln_1p(),
        None => r2,
    };
    use crate::essential::EpipolarRows;
    use nalgebra::{SMatrix, SVector};
    // The squared angular errors come from the batched kernel (four pairs at a time, the same
    // values bit for bit as `angular_epipolar_error_sq`): the refinement evaluates every pair
    // some 70 times, and this was a fifth of verification's time.
    let mut errors = vec![0.0; pairs.len()];
    let mut cost = |p: &RelativePose| -> f64 {
        EpipolarRows::new(&p.essential()).errors_sq(pairs, &mut errors);
        errors.iter().map(|&r2| rho(r2)).sum()
    };
    let mut squared = vec![0.0; pairs.len()];
    let mut residuals = |p: &RelativePose, out: &mut Vec<f64>| {
        let e = p.essential();
        EpipolarRows::new(&e).errors_sq(pairs, &mut squared);
        out.clear();
        out.extend(
            squared
                .iter()
                .zip(pairs)
                .map(|(&r2, d)| r2.sqrt() * sign_of(&e, d)),
        );
    };
    let mut current = *pose;
    let mut c = cost(&current);
    if pairs.len() < 6 || !c.is_finite() {
        return (current, c);
    }
    // Tangent basis of the translation sphere at t.
    let basis = |t: &Vector3<f64>| {
        let a = if t.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let b1 = t.cross(&a).normalize();
        let b2 = t.cross(&b1);
        (b1, b2)
    };
    let apply = |p: &RelativePose, d: &SVector<f64, 5>| {
        let (b1, b2) = basis(&p.translation);
        RelativePose {
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * p.rotation,
            translation: (p.translation + b1 * d[3] + b2 * d[4]).normalize(),
        }
    };
    let mut lambda = 1e-4;
    let (mut r0, mut r1) = (Vec::new(), Vec::new());
    let mut jac = vec![[0.0f64; 5]; pairs.len()];
    for _ in 0..iterations {
        residuals(&current, &mut r0);
        let mut jtj = SMatrix::<f64, 5, 5>::zeros();
        let mut jtr = SVector::<f64, 5>::zeros();
        // Forward differences: five extra residual evaluations per iteration are cheap here.
        let h = 1e-7;
        for k in 0..5 {
            let mut d = SVector::<f64, 5>::zeros();
            d[k] = h;
            residuals(&apply(&current, &d), &mut r1);
            for i in 0..pairs.len() {
                jac[i][k] = (r1[i] - r0[i]) / h;
            }
        }
        for i in 0..pairs.len() {
            let j = SVector::<f64, 5>::from_row_slice(&jac[i]);
            // IRLS weight of the Cauchy loss: rho'(r²).
            let w = match loss_scale {
                Some(s) => 1.0 / (1.0 + r0[i] * r0[i] / (s * s)),
                None => 1.0,
            };
            jtj += j * j.transpose() * w;
            jtr += j * r0[i] * w;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj;
            for k in 0..5 {
                a[(k, k)] += lambda * (1.0 + jtj[(k, k)]);
            }
            let Some(step) = a.lu().solve(&(-jtr)) else {
                break;
            };
            let cand = apply(&current, &step);
            let cc = cost(&cand);
            if cc < c {
                let rel = (c - cc) / c.max(1e-300);
                current = cand;
                c = cc;
                lambda = (lambda * 0.3).max(1e-12);
                improved = rel > 1e-10;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (current, c)
}

/// Sign of the algebraic epipolar error, so that residuals are differentiable through zero.
fn sign_of(e: &Matrix3<f64>, d: &BearingPair) -> f64 {
    if d.x2.dot(&(e * d.x1)) < 0.0 {
        -1.0
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::essential::tests::{essential_from_pose, synthetic_pair};

    #[test]
    fn decomposition_and_cheirality_recover_pose() {
        for seed in 0..20 {
            let (r, t, pairs) = synthetic_pair(100 + seed, 20, seed % 2 == 0);
            let e = essential_from_pose(&r, &t);
            let (pose, count) = relative_pose_from_essential(&e, &pairs).unwrap();
            assert_eq!(count, pairs.len());
            assert!(pose.rotation.angle_to(&r) < 1e-10, "seed {seed}");
            assert!((pose.translation - t).norm() < 1e-10);
        }
    }

    #[test]
    fn refinement_reduces_noisy_error() {
        use rand::{Rng, SeedableRng};
        let (r, t, pairs) = synthetic_pair(77, 200, true);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noisy: Vec<BearingPair> = pairs
            .iter()
            .map(|p| {
                let n = Vector3::new(
                    rng.random_range(-1e-3..1e-3),
                    rng.random_range(-1e-3..1e-3),
                    rng.random_range(-1e-3..1e-3),
                );
                BearingPair::new(p.x1, p.x2 + n)
            })
            .collect();
        // Start from a perturbed pose; refinement must land near the truth.
        let start = RelativePose {
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.01, -0.02, 0.01)) * r,
            translation: (t + Vector3::new(0.05, 0.0, -0.03)).normalize(),
        };
        let (refined, cost) = refine_relative_pose(&start, &noisy, 30, None);
        assert!(
            refined.rotation.angle_to(&r) < 2e-3,
            "{}",
            refined.rotation.angle_to(&r)
        );
        assert!(refined.translation.dot(&t) > 0.999);
        let (exact, c0) = refine_relative_pose(&start, &pairs, 50, Some(1e-3));
        assert!(
            exact.rotation.angle_to(&r) < 1e-8 && c0 < 1e-20,
            "{}",
            exact.rotation.angle_to(&r)
        );
        assert!(cost.is_finite());
    }

    #[test]
    fn triangulation_of_exact_rays() {
        let r = Rotation3::from_euler_angles(0.1, -0.2, 0.05);
        let t = Vector3::new(0.3, -0.1, 0.2);
        let p = Vector3::new(0.5, 0.2, 4.0);
        let q = r * p + t;
        let (l1, l2) = triangulate_depths(&r, &t, &p.normalize(), &q.normalize()).unwrap();
        assert!((l1 - p.norm()).abs() < 1e-12 && (l2 - q.norm()).abs() < 1e-12);
        // Parallel rays (pure rotation, no baseline) carry no depth.
        let x = Vector3::new(0.0, 0.0, 1.0);
        assert!(triangulate_depths(&Rotation3::identity(), &Vector3::zeros(), &x, &x).is_none());
        assert!(decompose_essential(&Matrix3::from_element(f64::NAN)).is_none());
    }
}
