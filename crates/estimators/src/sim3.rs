use endosfm_geometry::Sim3;
use nalgebra::Vector3;

use crate::ransac::Estimator;

/// One correspondence: `target ≈ S(source)`, with the length that normalises its residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPair {
    /// The point in the source model.
    pub source: Vector3<f64>,
    /// The same point in the target model.
    pub target: Vector3<f64>,
    /// A length in target units (e.g. the point's depth); the residual is divided by it.
    pub scale: f64,
}

/// Sim3 from 3 point pairs (minimal) or more (least squares), both by Umeyama's method; the
/// residual is `|S(source) - target|² / scale²`.
///
/// Robust similarity (Sim3) between two 3D point sets, as an [`Estimator`] for [`LoRansac`].
///
/// Used to align two reconstructions of overlapping video chunks on the 3D points they share:
/// each correspondence is one point in the source model and the same point in the target model.
/// Models of monocular video have an unknown scale each, so the residual is relative: the
/// distance in the target model divided by a per-datum length of that model (typically the
/// point's depth in a camera that sees it). The inlier threshold is then a fraction ("5 % of the
/// depth") and means the same for every pair of chunks, whatever their scales.
///
/// [`LoRansac`]: crate::LoRansac
#[derive(Debug, Clone, Copy, Default)]
pub struct Sim3Estimator;

impl Estimator for Sim3Estimator {
    type Datum = PointPair;
    type Model = Sim3;

    fn min_samples(&self) -> usize {
        3
    }

    fn estimate(&self, samples: &[PointPair]) -> Vec<Sim3> {
        let src: Vec<Vector3<f64>> = samples.iter().map(|p| p.source).collect();
        let dst: Vec<Vector3<f64>> = samples.iter().map(|p| p.target).collect();
        // Umeyama returns None for collinear or coincident samples: no model, not a panic.
        Sim3::umeyama(&src, &dst, true).into_iter().collect()
    }

    fn residual(&self, model: &Sim3, datum: &PointPair) -> f64 {
        (model.transform_point(&datum.source) - datum.target).norm_squared()
            / (datum.scale * datum.scale)
    }

    fn is_valid(&self, datum: &PointPair) -> bool {
        datum
            .source
            .iter()
            .chain(datum.target.iter())
            .all(|v| v.is_finite())
            && datum.scale.is_finite()
            && datum.scale > 0.0
    }

    fn min_nonminimal_samples(&self) -> usize {
        // A few more than minimal, so that local optimisation averages noise.
        6
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LoRansac, RansacError, RansacOptions};
    use nalgebra::UnitQuaternion;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn truth() -> Sim3 {
        Sim3::new(
            2.7,
            UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0),
            Vector3::new(4.0, -2.0, 7.5),
        )
    }

    /// `n` points in a tube-like cloud, the first `outliers` of the targets replaced by random
    /// points; exact (noise-free) inliers.
    fn data(n: usize, outliers: usize, seed: u64) -> (Vec<PointPair>, Vec<bool>) {
        let s = truth();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pairs = Vec::new();
        let mut inlier = Vec::new();
        for i in 0..n {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let src = Vector3::new(a.cos(), a.sin(), rng.random_range(0.0..10.0));
            let mut dst = s.transform_point(&src);
            if i < outliers {
                dst += Vector3::new(
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-20.0..20.0),
                );
            }
            pairs.push(PointPair {
                source: src,
                target: dst,
                scale: s.scale * 3.0,
            });
            inlier.push(i >= outliers);
        }
        (pairs, inlier)
    }

    fn ransac(seed: u64) -> LoRansac<Sim3Estimator> {
        LoRansac::new(
            Sim3Estimator,
            RansacOptions {
                max_error: 0.01,
                seed,
                ..Default::default()
            },
        )
    }

    #[test]
    fn recovers_the_exact_similarity_among_outliers() {
        let (pairs, inlier) = data(200, 90, 7);
        let report = ransac(3).run(&pairs).expect("a model");
        let (s, t) = (report.model, truth());
        assert!((s.scale - t.scale).abs() < 1e-9, "scale {}", s.scale);
        assert!(s.rotation.angle_to(&t.rotation) < 1e-9);
        assert!((s.translation - t.translation).norm() < 1e-8);
        // Exactly the planted inliers: outliers moved by up to 20 units are far off.
        let wrong = report
            .inliers
            .iter()
            .zip(&inlier)
            .filter(|(a, b)| a != b)
            .count();
        assert!(wrong <= 1, "{wrong} misclassified");
        assert_eq!(
            report.num_inliers,
            inlier.iter().filter(|&&b| b).count() - wrong
        );
    }

    #[test]
    fn deterministic_for_a_seed_and_scale_free_threshold() {
        let (pairs, _) = data(100, 40, 11);
        let a = ransac(5).run(&pairs).unwrap();
        let b = ransac(5).run(&pairs).unwrap();
        assert_eq!(a.model, b.model);
        assert_eq!(a.inliers, b.inliers);
        // The same data in a world 1000 times larger (scales too) give the same inliers.
        let big: Vec<PointPair> = pairs
            .iter()
            .map(|p| PointPair {
                source: p.source,
                target: p.target * 1000.0,
                scale: p.scale * 1000.0,
            })
            .collect();
        let c = ransac(5).run(&big).unwrap();
        assert_eq!(a.inliers, c.inliers);
        assert!((c.model.scale / a.model.scale - 1000.0).abs() < 1e-6);
    }

    #[test]
    fn degenerate_and_invalid_data_are_errors() {
        // Collinear points: the rotation about their line is undetermined.
        let line: Vec<PointPair> = (0..20)
            .map(|i| {
                let p = Vector3::new(i as f64, 0.0, 0.0);
                PointPair {
                    source: p,
                    target: p * 2.0,
                    scale: 1.0,
                }
            })
            .collect();
        assert!(matches!(ransac(0).run(&line), Err(RansacError::NoModel)));
        assert!(matches!(
            ransac(0).run(&line[..2]),
            Err(RansacError::NotEnoughData { .. })
        ));
        let (mut pairs, _) = data(10, 0, 1);
        pairs[4].scale = 0.0;
        assert!(matches!(
            ransac(0).run(&pairs),
            Err(RansacError::InvalidDatum { index: 4 })
        ));
    }
}
