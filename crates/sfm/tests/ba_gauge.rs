//! Gauge handling, local BA, determinism, dense/sparse agreement, degenerate input.

use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{
    global_bundle_adjustment, local_bundle_adjustment, solve, BaError, BaImage, BaObservation,
    BaOptions, BaProblem, BaSelection, BlockState, Gauge, LinearSolverType, Termination,
};
use nalgebra::{Vector2, Vector3};

fn spec(seed: u64) -> SyntheticSpec {
    SyntheticSpec {
        num_images: 16,
        num_points: 400,
        noise_px: 0.5,
        seed,
        ..Default::default()
    }
}

#[test]
fn two_image_gauge_holds_first_pose_and_scale() {
    let syn = generate(&spec(1));
    let mut p = syn.initial.clone();
    let s = global_bundle_adjustment(&mut p, &BaOptions::default()).unwrap();
    assert!(s.termination.is_convergence(), "{s:?}");
    assert_eq!(
        p.images[0].cam_from_world,
        syn.initial.images[0].cam_from_world
    );
    // Exactly one translation coordinate of image 1 is held.
    let t0 = syn.initial.images[1].cam_from_world.translation;
    let t1 = p.images[1].cam_from_world.translation;
    let fixed = (0..3).filter(|&k| t0[k] == t1[k]).count();
    assert_eq!(fixed, 1);
    assert_eq!(s.num_parameters, 6 * 15 - 1 + 2 + 3 * 400);
}

#[test]
fn free_gauge_converges_to_the_same_cost_without_drift() {
    let syn = generate(&spec(2));
    let mut fixed = syn.initial.clone();
    let sf = global_bundle_adjustment(&mut fixed, &BaOptions::default()).unwrap();
    let mut free = syn.initial.clone();
    let opts = BaOptions {
        gauge: Gauge::Unfixed,
        ..Default::default()
    };
    let su = global_bundle_adjustment(&mut free, &opts).unwrap();
    assert!(su.termination.is_convergence(), "{su:?}");
    assert!(
        (su.final_cost - sf.final_cost).abs() < 1e-4 * sf.final_cost,
        "{} vs {}",
        su.final_cost,
        sf.final_cost
    );
    // The damped steps leave the null space alone: centroid and spread of the cameras barely move.
    let c = |p: &BaProblem| -> (Vector3<f64>, f64) {
        let cs: Vec<_> = p.images.iter().map(|i| i.cam_from_world.center()).collect();
        let m = cs.iter().sum::<Vector3<f64>>() / cs.len() as f64;
        (
            m,
            cs.iter().map(|x| (x - m).norm()).sum::<f64>() / cs.len() as f64,
        )
    };
    let (m0, s0) = c(&syn.initial);
    let (m1, s1) = c(&free);
    assert!(
        (m1 - m0).norm() < 0.05 * s0,
        "centroid drift {}",
        (m1 - m0).norm()
    );
    assert!((s1 / s0 - 1.0).abs() < 0.05, "scale drift {}", s1 / s0);
}

#[test]
fn local_ba_moves_only_the_variable_part() {
    let syn = generate(&spec(3));
    let mut p = syn.initial.clone();
    let variable = [6usize, 7, 8];
    let s = local_bundle_adjustment(&mut p, &variable, &BaOptions::default()).unwrap();
    assert!(s.final_cost < s.initial_cost);
    let sel = BaSelection::local(&syn.initial, &variable);
    for (i, img) in p.images.iter().enumerate() {
        if !variable.contains(&i) {
            assert_eq!(
                img.cam_from_world, syn.initial.images[i].cam_from_world,
                "image {i}"
            );
        } else {
            assert_ne!(
                img.cam_from_world, syn.initial.images[i].cam_from_world,
                "image {i}"
            );
        }
    }
    let mut moved = 0;
    for (j, x) in p.points.iter().enumerate() {
        if sel.points[j] == BlockState::Excluded {
            assert_eq!(*x, syn.initial.points[j]);
        } else if *x != syn.initial.points[j] {
            moved += 1;
        }
    }
    assert!(moved > 0);
    // Neighbours are constant, so no gauge coordinate is fixed on the variable images.
    assert_eq!(s.num_camera_parameters, 3 * 6 + 2);
}

#[test]
fn results_are_deterministic_and_independent_of_threads() {
    let syn = generate(&spec(4));
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut p = syn.initial.clone();
            let s = global_bundle_adjustment(&mut p, &BaOptions::default()).unwrap();
            (s.final_cost, s.iterations, p.points, p.cameras)
        })
    };
    let a = run(1);
    let b = run(2);
    let c = run(2);
    assert_eq!(a.0.to_bits(), b.0.to_bits());
    assert_eq!(a.1, b.1);
    assert_eq!(a.2, b.2);
    assert_eq!(b.3, c.3);
}

#[test]
fn dense_and_sparse_schur_agree() {
    let mut syn = generate(&SyntheticSpec {
        shared_camera: false,
        model: CameraModelId::Radial,
        ..spec(5)
    });
    let mut sums = Vec::new();
    for ls in [LinearSolverType::DenseSchur, LinearSolverType::SparseSchur] {
        let mut p = syn.initial.clone();
        let mut opts = BaOptions::default();
        opts.solver.linear_solver = ls;
        let s = global_bundle_adjustment(&mut p, &opts).unwrap();
        assert_eq!(s.linear_solver, ls);
        sums.push((s.final_cost, s.iterations));
    }
    assert!((sums[0].0 - sums[1].0).abs() < 1e-8 * sums[0].0, "{sums:?}");
    assert_eq!(sums[0].1, sums[1].1);
    syn.initial.points.clear();
}

#[test]
fn single_camera_with_points_at_infinity_is_reported() {
    let cam = Camera::new(
        CameraModelId::SimplePinhole,
        640,
        480,
        vec![500.0, 320.0, 240.0],
    )
    .unwrap();
    let mut p = BaProblem {
        cameras: vec![cam.clone()],
        images: vec![BaImage {
            camera: 0,
            cam_from_world: Rigid3::identity(),
        }],
        ..Default::default()
    };
    for j in 0..50 {
        let dir = Vector3::new(-0.3 + 0.012 * j as f64, 0.2 - 0.008 * j as f64, 1.0);
        let x = dir * 1e9;
        p.points.push(x);
        let uv = cam.project(&x).unwrap() + Vector2::new(0.3, -0.2);
        p.observations.push(BaObservation {
            image: 0,
            point: j,
            uv,
        });
    }
    let opts = BaOptions {
        gauge: Gauge::Unfixed,
        ..Default::default()
    };
    let s = global_bundle_adjustment(&mut p, &opts).unwrap();
    assert_eq!(s.num_underconstrained_points, 50);
    assert!(s.final_cost.is_finite() && s.final_cost <= s.initial_cost);
    assert!(p.points.iter().all(|x| x.iter().all(|v| v.is_finite())));
    // Translation is unobservable from points at infinity (it drifts freely); a point behind the
    // (reset) camera is dropped and counted, not a crash.
    p.images[0].cam_from_world = Rigid3::identity();
    p.points.push(Vector3::new(0.0, 0.0, -5.0));
    p.observations.push(BaObservation {
        image: 0,
        point: 50,
        uv: Vector2::new(320.0, 240.0),
    });
    let s = global_bundle_adjustment(&mut p, &opts).unwrap();
    assert_eq!(s.num_dropped_observations, 1);
}

#[test]
fn empty_and_invalid_problems() {
    let mut empty = BaProblem::default();
    let s = global_bundle_adjustment(&mut empty, &BaOptions::default()).unwrap();
    assert_eq!(s.termination, Termination::NothingToOptimize);

    let syn = generate(&spec(6));
    let mut bad = syn.initial.clone();
    bad.observations[17].point = 100_000;
    let e = global_bundle_adjustment(&mut bad, &BaOptions::default()).unwrap_err();
    assert_eq!(
        e,
        BaError::ObservationPoint {
            index: 17,
            point: 100_000,
            num_points: 400
        }
    );
    assert!(e.to_string().contains("observation 17"));

    let mut bad = syn.initial.clone();
    bad.points[3].x = f64::NAN;
    assert_eq!(
        global_bundle_adjustment(&mut bad, &BaOptions::default()).unwrap_err(),
        BaError::NonFinite {
            what: "point",
            index: 3
        }
    );

    let mut bad = syn.initial.clone();
    bad.cameras[0].params.pop();
    assert!(matches!(
        global_bundle_adjustment(&mut bad, &BaOptions::default()),
        Err(BaError::CameraParams { index: 0, .. })
    ));

    let mut p = syn.initial.clone();
    let sel = BaSelection {
        images: vec![BlockState::Variable; 3],
        ..BaSelection::global(&p)
    };
    assert!(matches!(
        solve(&mut p, &sel, &BaOptions::default()),
        Err(BaError::SelectionSize { what: "image", .. })
    ));
    let opts = BaOptions {
        loss: endosfm_sfm::bundle_adjustment::LossFunction::Cauchy { scale: -1.0 },
        ..Default::default()
    };
    assert!(matches!(
        global_bundle_adjustment(&mut p, &opts),
        Err(BaError::InvalidLoss(_))
    ));
    assert_eq!(
        p.points, syn.initial.points,
        "failed solves leave the problem untouched"
    );
}

#[test]
fn iteration_limit_is_reported() {
    let syn = generate(&spec(7));
    let mut p = syn.initial.clone();
    let mut opts = BaOptions::default();
    opts.solver.max_num_iterations = 2;
    opts.solver.function_tolerance = 0.0;
    let s = global_bundle_adjustment(&mut p, &opts).unwrap();
    assert_eq!(s.termination, Termination::MaxIterations);
    assert_eq!(s.iterations, 2);
    assert!(s.final_cost < s.initial_cost);
    assert!(s.time_per_iteration_s > 0.0);
}
