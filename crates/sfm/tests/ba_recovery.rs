//! Bundle adjustment recovers ground truth from perturbed synthetic problems.

use endosfm_geometry::{CameraModelId, Sim3};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{global_bundle_adjustment, BaOptions, BaProblem};
use nalgebra::Vector3;

const MODELS: [CameraModelId; 7] = [
    CameraModelId::SimplePinhole,
    CameraModelId::Pinhole,
    CameraModelId::SimpleRadial,
    CameraModelId::Radial,
    CameraModelId::OpenCv,
    CameraModelId::OpenCvFisheye,
    CameraModelId::FullOpenCv,
];

fn centres(p: &BaProblem) -> Vec<Vector3<f64>> {
    p.images.iter().map(|i| i.cam_from_world.center()).collect()
}

/// Max camera-centre error after the best similarity alignment, relative to the path length.
fn centre_error(est: &BaProblem, truth: &BaProblem) -> f64 {
    let a = centres(est);
    let b = centres(truth);
    let s = Sim3::umeyama(&a, &b, true).expect("alignment");
    let len = (b[0] - b[b.len() - 1]).norm();
    a.iter()
        .zip(&b)
        .map(|(x, y)| (s.transform_point(x) - y).norm())
        .fold(0.0, f64::max)
        / len
}

fn max_rel_param_error(est: &BaProblem, truth: &BaProblem) -> f64 {
    let mut m = 0.0f64;
    for (c, t) in est.cameras.iter().zip(&truth.cameras) {
        for (i, (a, b)) in c.params.iter().zip(&t.params).enumerate() {
            let name = c.model.param_names()[i];
            let scale = if matches!(name, "f" | "fx" | "fy" | "cx" | "cy") {
                b.abs()
            } else {
                1.0
            };
            m = m.max((a - b).abs() / scale);
        }
    }
    m
}

/// Max pixel difference between estimated and true intrinsics over a grid of normalised points.
fn projection_difference(est: &BaProblem, truth: &BaProblem) -> f64 {
    let mut m = 0.0f64;
    for (c, t) in est.cameras.iter().zip(&truth.cameras) {
        for i in 0..=10 {
            for j in 0..=10 {
                let p = Vector3::new(-0.35 + 0.07 * i as f64, -0.28 + 0.056 * j as f64, 1.0);
                let (a, b) = (c.project(&p).unwrap(), t.project(&p).unwrap());
                m = m.max((a - b).norm());
            }
        }
    }
    m
}

#[test]
fn noise_free_problems_recover_truth_for_every_model() {
    for (n, model) in MODELS.into_iter().enumerate() {
        let spec = SyntheticSpec {
            num_images: 12,
            num_points: 250,
            noise_px: 0.0,
            model,
            seed: 10 + n as u64,
            ..Default::default()
        };
        let syn = generate(&spec);
        let mut p = syn.initial.clone();
        let mut opts = BaOptions::default();
        opts.solver.function_tolerance = 1e-14;
        opts.solver.gradient_tolerance = 1e-14;
        opts.solver.parameter_tolerance = 1e-14;
        opts.solver.max_num_iterations = 200;
        let s = global_bundle_adjustment(&mut p, &opts).unwrap();
        let rms = (2.0 * s.final_cost / s.num_observations as f64).sqrt();
        let ce = centre_error(&p, &syn.truth);
        let pe = max_rel_param_error(&p, &syn.truth);
        eprintln!("{model}: {s:?} rms {rms:e} centre {ce:e} params {pe:e}");
        assert!(s.initial_cost > 1e2, "{model}: perturbation too small");
        assert!(rms < 1e-6, "{model}: rms {rms}");
        assert!(ce < 1e-6, "{model}: centre error {ce}");
        if model == CameraModelId::FullOpenCv {
            // The rational model's higher-order terms trade off over a limited field of view:
            // compare the projection functions instead of the coefficients.
            let d = projection_difference(&p, &syn.truth);
            assert!(d < 1e-6, "{model}: projection difference {d} px");
        } else {
            assert!(pe < 1e-6, "{model}: intrinsics error {pe}");
        }
        assert_eq!(s.num_dropped_observations, 0);
    }
}
