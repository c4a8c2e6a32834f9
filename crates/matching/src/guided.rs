use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use endosfm_estimators::angular_epipolar_error_sq;

use crate::matcher::{DescriptorSet, MatchOptions};

/// Mutual best matches under the epipolar constraint `x2ᵀ M x1 ≈ 0` on rays (`M` an essential
/// matrix or a fundamental matrix on rays). `rays1[i]` is None for keypoints outside the camera's
/// domain. `max_error_sq` is the squared angular threshold.
///
/// Used after verification: matching again with the epipolar constraint, so that
/// features whose unconstrained nearest neighbour was wrong can still find their partner.
///
/// Candidates are the pairs within the angular threshold of each other's epipolar plane; among
/// them each feature takes its most similar partner and only mutual choices are kept.
pub fn guided_match(
    d1: &DescriptorSet,
    d2: &DescriptorSet,
    rays1: &[Option<Vector3<f64>>],
    rays2: &[Option<Vector3<f64>>],
    model: &Matrix3<f64>,
    max_error_sq: f64,
    options: &MatchOptions,
) -> Vec<[u32; 2]> {
    let (n1, n2) = (d1.len().min(rays1.len()), d2.len().min(rays2.len()));
    if n1 == 0 || n2 == 0 || d1.dim() != d2.dim() {
        return Vec::new();
    }
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    // Epipolar planes of every ray in both directions, then row bests with the constraint.
    let row_best: Vec<Option<(u32, f32)>> = (0..n1)
        .into_par_iter()
        .map(|i| {
            let x1 = rays1[i]?;
            let mut best: Option<(u32, f32)> = None;
            for (j, r2) in rays2.iter().enumerate().take(n2) {
                let Some(x2) = r2 else { continue };
                if angular_epipolar_error_sq(model, &x1, x2) > max_error_sq {
                    continue;
                }
                let s = dot(d1.row(i), d2.row(j));
                if best.is_none_or(|b| s > b.1) {
                    best = Some((j as u32, s));
                }
            }
            best
        })
        .collect();
    let col_best: Vec<Option<(u32, f32)>> = (0..n2)
        .into_par_iter()
        .map(|j| {
            let x2 = rays2[j]?;
            let mut best: Option<(u32, f32)> = None;
            for (i, r1) in rays1.iter().enumerate().take(n1) {
                let Some(x1) = r1 else { continue };
                if angular_epipolar_error_sq(model, x1, &x2) > max_error_sq {
                    continue;
                }
                let s = dot(d1.row(i), d2.row(j));
                if best.is_none_or(|b| s > b.1) {
                    best = Some((i as u32, s));
                }
            }
            best
        })
        .collect();
    row_best
        .iter()
        .enumerate()
        .filter_map(|(i, b)| {
            let (j, s) = (*b)?;
            if options.mutual && col_best[j as usize].map(|c| c.0) != Some(i as u32) {
                return None;
            }
            if options.min_similarity.is_some_and(|t| s < t) {
                return None;
            }
            Some([i as u32, j])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn constraint_resolves_ambiguous_descriptors() {
        // Two features with identical descriptors: unconstrained matching is ambiguous, the
        // epipolar constraint picks the geometrically consistent partner.
        let r = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0);
        let t = Vector3::new(1.0, 0.0, 0.0);
        let e = endosfm_estimators::RelativePose {
            rotation: r,
            translation: t,
        }
        .essential();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let pts: Vec<Vector3<f64>> = (0..20)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(3.0..6.0),
                )
            })
            .collect();
        let rays1: Vec<_> = pts.iter().map(|p| Some(p.normalize())).collect();
        let rays2: Vec<_> = pts.iter().map(|p| Some((r * p + t).normalize())).collect();
        let mut v = Vec::new();
        for i in 0..20 {
            // Features 0 and 1 share a descriptor.
            let k = if i == 1 { 0 } else { i };
            v.extend((0..8).map(|d| {
                if d == k % 8 {
                    1.0 + k as f32
                } else {
                    (k as f32 * 0.37 + d as f32).sin()
                }
            }));
        }
        let d = DescriptorSet::from_f32(8, v).unwrap();
        let m = guided_match(&d, &d, &rays1, &rays2, &e, 1e-6, &MatchOptions::default());
        assert!(m.contains(&[0, 0]) && m.contains(&[1, 1]), "{m:?}");
        assert!(m.iter().all(|[i, j]| i == j));
    }
}
