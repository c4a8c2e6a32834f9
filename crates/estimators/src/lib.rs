//! endosfm-estimators: native minimal solvers and a generic, seeded LO-RANSAC.
//!
//! * Essential matrices ([`essential_five_point`]): five-point essential matrix (Stewénius' Gröbner-basis formulation of Nistér's
//!   constraints) and the linear N-point essential matrix, both on unit bearing vectors, so any
//!   camera model whose pixels unproject to rays (fisheye beyond 180° included) works.
//! * Fundamental matrices ([`fundamental_seven_point`], [`fundamental_eight_point`]): seven- and eight-point fundamental matrix (Hartley-normalised for pixels).
//! * Homographies ([`homography_dlt`]): four-point (and N-point) normalised DLT homography.
//! * [`relative_pose_from_essential`]: relative pose from an essential matrix (decomposition plus cheirality on rays).
//! * [`Sim3Estimator`]: robust similarity between two 3D point sets (aligning chunk models).
//! * Absolute pose ([`estimate_absolute_pose`]): Lambda Twist P3P in [`LoRansac`], the pose then
//!   refined with its inlier set to a fixed point.
//! * RANSAC: the [`Estimator`] trait and [`LoRansac`] (confidence-driven iteration count, MSAC
//!   scoring, local optimisation by re-estimation on the inliers, uniform or progressive (PROSAC)
//!   sampling, deterministic for a seed).
//!
//! Conventions: correspondences are (x1 in camera 1, x2 in camera 2); essential and fundamental
//! matrices satisfy `x2ᵀ E x1 = 0`; relative poses are `cam2_from_cam1` (`x2 = R x1 + t`), as in
//! COLMAP's `two_view_geometries`.

#![deny(missing_docs)]

mod essential;
mod fundamental;
mod homography;
mod linalg;
mod p3p;
mod poly;
mod pose;
mod prosac;
mod ransac;
mod sim3;

pub use essential::{
    angular_epipolar_error_sq, essential_five_point, essential_linear, project_to_essential_matrix,
    EssentialEstimator,
};
pub use fundamental::{
    fundamental_eight_point, fundamental_eight_point_2d, fundamental_seven_point,
    hartley_normalization, sampson_error_sq, FundamentalEstimator,
};
pub use homography::{
    angular_transfer_error_sq, homography_dlt, homography_dlt_2d, HomographyEstimator,
};
pub use p3p::{
    angular_error, estimate_absolute_pose, p3p, refine_pose, tangent_basis, AbsolutePoseEstimator,
    AbsolutePoseOptions, AbsolutePoseResult, BearingPoint,
};
pub use pose::{
    decompose_essential, refine_relative_pose, relative_pose_from_essential, triangulate_depths,
    RelativePose,
};
pub use ransac::{
    required_iterations, Estimator, LoRansac, Ranking, RansacError, RansacOptions, RansacReport,
    Sampler,
};
pub use sim3::{PointPair, Sim3Estimator};

use nalgebra::Vector3;

/// One correspondence between two views as unit bearing vectors (rays in each camera frame).
///
/// Any homogeneous representation works for the epipolar and homography constraints; the
/// residuals assume unit length (angular errors), so use [`BearingPair::new`] to normalise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BearingPair {
    /// Ray in camera 1.
    pub x1: Vector3<f64>,
    /// Ray in camera 2.
    pub x2: Vector3<f64>,
}

impl BearingPair {
    /// Whether both rays are finite (what every two-view estimator requires of a datum).
    pub fn is_finite(&self) -> bool {
        self.x1.iter().chain(self.x2.iter()).all(|v| v.is_finite())
    }

    /// Normalises both rays to unit length.
    pub fn new(x1: Vector3<f64>, x2: Vector3<f64>) -> Self {
        Self {
            x1: x1.normalize(),
            x2: x2.normalize(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::essential::tests::synthetic_pair;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Half the pairs replaced by random rays; returns data and the true inlier mask.
    fn with_outliers(pairs: &[BearingPair], seed: u64) -> (Vec<BearingPair>, Vec<bool>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut rand_ray = || {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.2..1.0),
            )
        };
        let mut data = Vec::new();
        let mut truth = Vec::new();
        for (i, p) in pairs.iter().enumerate() {
            if i % 2 == 0 {
                data.push(*p);
                truth.push(true);
            } else {
                data.push(BearingPair::new(p.x1, rand_ray()));
                truth.push(false);
            }
        }
        (data, truth)
    }

    fn run_essential(data: &[BearingPair], seed: u64) -> RansacReport<nalgebra::Matrix3<f64>> {
        let opts = RansacOptions {
            max_error: 3.0 / 500.0,
            seed,
            ..Default::default()
        };
        LoRansac::new(EssentialEstimator, opts).run(data).unwrap()
    }

    #[test]
    fn ransac_recovers_relative_pose_at_half_outliers() {
        for (seed, wide) in [(1u64, false), (2, true), (3, false), (4, true)] {
            let (r, t, pairs) = synthetic_pair(seed, 400, wide);
            let (data, truth) = with_outliers(&pairs, seed);
            let rep = run_essential(&data, seed);
            let inl: Vec<BearingPair> = data
                .iter()
                .zip(&rep.inliers)
                .filter(|(_, &b)| b)
                .map(|(d, _)| *d)
                .collect();
            let (pose, _) = relative_pose_from_essential(&rep.model, &inl).unwrap();
            // Exact inliers, but the few outliers that fall within 3 px of an epipolar plane take
            // part in local optimisation, so the pose is accurate to their pull, not to 1e-8.
            let err = pose.rotation.angle_to(&r);
            assert!(err < 1e-3, "seed {seed}: rotation error {err}");
            assert!((pose.translation - t).norm() < 1e-2);
            // Every true inlier found; outliers accepted only by chance (within 3 px of a plane).
            let missed = truth
                .iter()
                .zip(&rep.inliers)
                .filter(|(t, r)| **t && !**r)
                .count();
            let false_pos = truth
                .iter()
                .zip(&rep.inliers)
                .filter(|(t, r)| !**t && **r)
                .count();
            assert_eq!(missed, 0, "seed {seed}");
            assert!(false_pos < 20, "seed {seed}: {false_pos} false positives");
        }
    }

    #[test]
    fn ransac_is_deterministic_for_a_seed() {
        let (_, _, pairs) = synthetic_pair(11, 300, true);
        let (data, _) = with_outliers(&pairs, 11);
        let a = run_essential(&data, 9);
        let b = run_essential(&data, 9);
        assert_eq!(a.model, b.model);
        assert_eq!(a.inliers, b.inliers);
        assert_eq!(a.iterations, b.iterations);
    }

    #[test]
    fn homography_and_fundamental_ransac() {
        // Pure rotation: all rays are H = R inliers; the homography recovers R exactly.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let r = nalgebra::UnitQuaternion::from_euler_angles(0.05, -0.1, 0.2);
        let pairs: Vec<BearingPair> = (0..200)
            .map(|_| {
                let x = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.2..1.0),
                );
                BearingPair::new(x, r * x)
            })
            .collect();
        let (data, _) = with_outliers(&pairs, 4);
        let opts = RansacOptions {
            max_error: 0.005,
            ..Default::default()
        };
        let h = LoRansac::new(HomographyEstimator, opts.clone())
            .run(&data)
            .unwrap();
        let hn = h.model / h.model.determinant().cbrt();
        assert!((hn - r.to_rotation_matrix().into_inner()).norm() < 1e-9);
        assert_eq!(h.num_inliers, 100);
        let (_, _, pairs) = synthetic_pair(5, 300, false);
        let (data, truth) = with_outliers(&pairs, 5);
        let f = LoRansac::new(FundamentalEstimator, opts)
            .run(&data)
            .unwrap();
        let missed = truth
            .iter()
            .zip(&f.inliers)
            .filter(|(t, r)| **t && !**r)
            .count();
        assert_eq!(missed, 0);
    }
}
