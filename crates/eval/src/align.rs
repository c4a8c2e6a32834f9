//! Robust similarity alignment of one trajectory onto another (camera centres), as used to compare a
//! reconstruction with ground truth or with another reconstruction: the estimators crate's
//! [`LoRansac`] over minimal 3-point samples (Umeyama, [`Sim3Estimator`]), ranked by inlier count,
//! then least squares on the inliers, iterated until the inlier set is stable.

use endosfm_estimators::{LoRansac, PointPair, Ranking, RansacOptions, Sim3Estimator};
use endosfm_geometry::Sim3;
use nalgebra::Vector3;

/// Options for [`robust_sim3`].
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct AlignOptions {
    /// Inlier threshold as a fraction of the target trajectory's extent (largest distance of a centre
    /// from the centroid). Reconstructions carry an arbitrary scale, so only a relative threshold is
    /// meaningful.
    pub inlier_fraction_of_extent: f64,
    /// RANSAC iterations (minimal samples drawn).
    pub iterations: usize,
    /// Seed of the sample generator: the same input and seed give the same alignment.
    pub seed: u64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        Self {
            inlier_fraction_of_extent: 0.05,
            iterations: 500,
            seed: 0,
        }
    }
}

/// A similarity `target ≈ sim3(source)` with the correspondences it explains.
#[derive(Debug, Clone)]
pub struct Alignment {
    /// The similarity that maps source points onto target points.
    pub sim3: Sim3,
    /// Per correspondence: whether it is within the inlier threshold after the final fit.
    pub inliers: Vec<bool>,
    /// The absolute inlier threshold used (target units).
    pub threshold: f64,
}

impl Alignment {
    /// How many correspondences are inliers.
    pub fn num_inliers(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// The best of [`AlignOptions::iterations`] minimal samples at the absolute `threshold`: most
/// inliers, ties to the lower truncated cost, no local optimisation (the caller's refit is it).
/// None when no sample gives a model.
fn ransac_sim3(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    threshold: f64,
    options: &AlignOptions,
) -> Option<Sim3> {
    let data: Vec<PointPair> = source
        .iter()
        .zip(target)
        .map(|(&source, &target)| PointPair {
            source,
            target,
            scale: 1.0,
        })
        .collect();
    let ransac = LoRansac::new(
        Sim3Estimator,
        RansacOptions {
            max_error: threshold,
            // A fixed number of samples: the confidence bound would stop early on clean data,
            // where the extra samples cost little.
            min_iterations: options.iterations,
            max_iterations: options.iterations,
            local_iterations: 0,
            seed: options.seed,
            sprt: false,
            // The alignment is judged by how many frames it explains: a tighter fit of fewer
            // frames (MSAC's choice on a drifting model) would raise the ATE over all frames.
            ranking: Ranking::InlierCount,
            ..Default::default()
        },
    );
    ransac.run(&data).ok().map(|r| r.model)
}

/// Aligns `source` onto `target` (same length, index-wise correspondences). `None` when there are
/// fewer than 3 correspondences or they are degenerate (coincident or collinear centres: a straight
/// trajectory does not fix the roll about its line; pass more structure, e.g. points, if needed).
pub fn robust_sim3(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    options: &AlignOptions,
) -> Option<Alignment> {
    let n = source.len();
    if n != target.len() || n < 3 {
        return None;
    }
    let centroid = target.iter().sum::<Vector3<f64>>() / n as f64;
    let extent = target
        .iter()
        .map(|p| (p - centroid).norm())
        .fold(0.0, f64::max);
    if !(extent > 0.0) {
        return None;
    }
    let threshold = options.inlier_fraction_of_extent * extent;
    let count_inliers = |s: &Sim3| -> (usize, f64) {
        let mut count = 0;
        let mut cost = 0.0;
        for (p, q) in source.iter().zip(target) {
            let e = (s.transform_point(p) - q).norm();
            if e < threshold {
                count += 1;
                cost += e * e;
            } else {
                cost += threshold * threshold;
            }
        }
        (count, cost)
    };

    let mut best: Option<(Sim3, usize, f64)> = None;
    if let Some(all) = Sim3::umeyama(source, target, true) {
        let (c, cost) = count_inliers(&all);
        best = Some((all, c, cost));
    }
    if n > 3 && options.iterations > 0 {
        if let Some(candidate) = ransac_sim3(source, target, threshold, options) {
            let (c, cost) = count_inliers(&candidate);
            // More inliers wins; ties go to the lower truncated cost (MSAC-style).
            if best
                .as_ref()
                .is_none_or(|(_, bc, bcost)| c > *bc || (c == *bc && cost < *bcost))
            {
                best = Some((candidate, c, cost));
            }
        }
    }
    let (mut sim3, _, _) = best?;
    // Least squares on the inlier set until it stops changing.
    let mut inliers = inlier_mask(&sim3, source, target, threshold);
    for _ in 0..10 {
        let (src, dst): (Vec<_>, Vec<_>) = source
            .iter()
            .zip(target)
            .zip(&inliers)
            .filter(|(_, &keep)| keep)
            .map(|((p, q), _)| (*p, *q))
            .unzip();
        let Some(refit) = Sim3::umeyama(&src, &dst, true) else {
            break;
        };
        let next = inlier_mask(&refit, source, target, threshold);
        sim3 = refit;
        if next == inliers {
            break;
        }
        inliers = next;
    }
    let inliers = inlier_mask(&sim3, source, target, threshold);
    Some(Alignment {
        sim3,
        inliers,
        threshold,
    })
}

fn inlier_mask(
    s: &Sim3,
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    threshold: f64,
) -> Vec<bool> {
    source
        .iter()
        .zip(target)
        .map(|(p, q)| (s.transform_point(p) - q).norm() < threshold)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn helix(n: usize) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.2;
                Vector3::new(t.cos(), t.sin(), 0.3 * t)
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_sim3_exactly() {
        let truth = Sim3::new(
            2.5,
            UnitQuaternion::from_euler_angles(0.3, -0.7, 1.1),
            Vector3::new(1.0, -2.0, 0.5),
        );
        let src = helix(40);
        let dst: Vec<_> = src.iter().map(|p| truth.transform_point(p)).collect();
        let a = robust_sim3(&src, &dst, &AlignOptions::default()).unwrap();
        assert_eq!(a.num_inliers(), 40);
        assert!((a.sim3.scale - 2.5).abs() < 1e-12);
        assert!(a.sim3.rotation.angle_to(&truth.rotation) < 1e-12);
        assert!((a.sim3.translation - truth.translation).norm() < 1e-12);
    }

    #[test]
    fn ignores_gross_outliers_and_is_deterministic() {
        let truth = Sim3::new(
            0.4,
            UnitQuaternion::from_euler_angles(-1.0, 0.2, 0.4),
            Vector3::new(3.0, 0.0, -1.0),
        );
        let src = helix(60);
        let mut dst: Vec<_> = src.iter().map(|p| truth.transform_point(p)).collect();
        for i in (0..60).step_by(4) {
            dst[i] += Vector3::new(5.0, -3.0, 2.0); // 25% outliers
        }
        let options = AlignOptions::default();
        let a = robust_sim3(&src, &dst, &options).unwrap();
        assert_eq!(a.num_inliers(), 45);
        assert!((a.sim3.scale - 0.4).abs() < 1e-9);
        assert!(a.sim3.rotation.angle_to(&truth.rotation) < 1e-9);
        let b = robust_sim3(&src, &dst, &options).unwrap();
        assert_eq!(a.sim3.translation, b.sim3.translation);
    }

    #[test]
    fn degenerate_input_gives_none() {
        let line: Vec<_> = (0..10).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(robust_sim3(&line, &line, &AlignOptions::default()).is_none());
        assert!(robust_sim3(&line[..2], &line[..2], &AlignOptions::default()).is_none());
        assert!(robust_sim3(&line, &line[..5], &AlignOptions::default()).is_none());
    }
}
