//! Robust losses: with gross outliers, a robust loss recovers the intrinsics that plain least
//! squares gets wrong; noisy problems converge to at most the ground-truth cost.

use endosfm_geometry::CameraModelId;
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{global_bundle_adjustment, BaOptions, LossFunction};

fn focal_error(
    p: &endosfm_sfm::bundle_adjustment::BaProblem,
    t: &endosfm_sfm::bundle_adjustment::BaProblem,
) -> f64 {
    (p.cameras[0].params[0] - t.cameras[0].params[0]).abs() / t.cameras[0].params[0]
}

#[test]
fn robust_losses_reject_outliers() {
    let spec = SyntheticSpec {
        num_images: 15,
        num_points: 400,
        noise_px: 0.5,
        outlier_fraction: 0.1,
        model: CameraModelId::Radial,
        seed: 21,
        ..Default::default()
    };
    let syn = generate(&spec);
    assert!(!syn.outliers.is_empty());
    // Reference: the same problem without the outlier observations, plain least squares.
    let outlier_set: std::collections::HashSet<usize> = syn.outliers.iter().copied().collect();
    let mut clean = syn.initial.clone();
    clean.observations = (0..clean.observations.len())
        .filter(|k| !outlier_set.contains(k))
        .map(|k| clean.observations[k])
        .collect();
    global_bundle_adjustment(&mut clean, &BaOptions::default()).unwrap();
    let reference = clean;
    let mut plain = syn.initial.clone();
    let s = global_bundle_adjustment(&mut plain, &BaOptions::default()).unwrap();
    let plain_err = focal_error(&plain, &reference);
    eprintln!("trivial: {s:?} focal error {plain_err:e}");
    for loss in [
        LossFunction::Huber { scale: 2.0 },
        LossFunction::SoftL1 { scale: 2.0 },
        LossFunction::Cauchy { scale: 2.0 },
    ] {
        let mut p = syn.initial.clone();
        let opts = BaOptions {
            loss,
            ..Default::default()
        };
        let s = global_bundle_adjustment(&mut p, &opts).unwrap();
        let err = focal_error(&p, &reference);
        eprintln!("{loss:?}: {s:?} focal error {err:e}");
        assert!(
            s.termination.is_convergence(),
            "{loss:?}: {:?}",
            s.termination
        );
        // Inlier residuals end near the noise level.
        let outliers: std::collections::HashSet<usize> = syn.outliers.iter().copied().collect();
        let mut sq = 0.0;
        let mut n = 0;
        for (k, o) in p.observations.iter().enumerate() {
            if outliers.contains(&k) {
                continue;
            }
            let img = &p.images[o.image];
            let uv = p.cameras[img.camera]
                .project(&img.cam_from_world.transform_point(&p.points[o.point]))
                .unwrap();
            sq += (uv - o.uv).norm_squared();
            n += 1;
        }
        let inlier_rms = (sq / n as f64).sqrt();
        eprintln!("{loss:?} inlier {inlier_rms} err {err}");
        assert!(inlier_rms < 0.8, "{loss:?}: inlier rms {inlier_rms}");
        if matches!(loss, LossFunction::Cauchy { .. }) {
            assert!(err < 1e-2, "{loss:?}: focal error {err}");
        }
        assert!(
            err < 0.2 * plain_err,
            "{loss:?}: {err} not better than least squares {plain_err}"
        );
    }
}

#[test]
fn noisy_problem_reaches_at_most_the_ground_truth_cost() {
    let spec = SyntheticSpec {
        num_images: 20,
        num_points: 600,
        noise_px: 1.0,
        seed: 4,
        ..Default::default()
    };
    let syn = generate(&spec);
    let (truth_cost, n) = syn.truth.cost(LossFunction::Trivial);
    let mut p = syn.initial.clone();
    let s = global_bundle_adjustment(&mut p, &BaOptions::default()).unwrap();
    assert_eq!(s.num_observations, n);
    assert!(
        s.final_cost <= truth_cost,
        "final {} > truth {}",
        s.final_cost,
        truth_cost
    );
    // The minimum is below the truth by about the number of parameters (χ² argument): not far.
    assert!(s.final_cost > 0.5 * truth_cost);
    let (recomputed, _) = p.cost(LossFunction::Trivial);
    assert!((recomputed - s.final_cost).abs() <= 1e-9 * s.final_cost);
}
