//! Tests of `transform.rs`: group identities, COLMAP conventions, Umeyama.

use super::*;
use nalgebra::{Unit, Vector3};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rot(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
    let a = Vector3::from(axis);
    if a.norm() < 1e-6 {
        return UnitQuaternion::identity();
    }
    UnitQuaternion::from_axis_angle(&Unit::new_normalize(a), angle)
}

fn v3() -> impl Strategy<Value = [f64; 3]> {
    [-10.0f64..10.0, -10.0f64..10.0, -10.0f64..10.0]
}

fn rigid() -> impl Strategy<Value = Rigid3> {
    (v3(), -3.2f64..3.2, v3()).prop_map(|(a, ang, t)| Rigid3::new(rot(a, ang), Vector3::from(t)))
}

fn sim() -> impl Strategy<Value = Sim3> {
    (0.01f64..100.0, v3(), -3.2f64..3.2, v3())
        .prop_map(|(s, a, ang, t)| Sim3::new(s, rot(a, ang), Vector3::from(t)))
}

fn close(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
    (a - b).norm() <= tol * (1.0 + a.norm().max(b.norm()))
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 500,
        rng_seed: RngSeed::Fixed(0x7a5f_0001),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn rigid_group_identities(a in rigid(), b in rigid(), c in rigid(), p in v3()) {
        let p = Vector3::from(p);
        // (a b)(p) = a(b(p)); Mul agrees with compose.
        prop_assert!(close(&a.compose(&b).transform_point(&p), &a.transform_point(&b.transform_point(&p)), 1e-12));
        prop_assert_eq!(a * b, a.compose(&b));
        let (ra, rb) = (&a, &b);
        prop_assert_eq!(ra * rb, a.compose(&b));
        // Associativity, inverse, inverse of a product.
        prop_assert!(close(&((a * b) * c).transform_point(&p), &(a * (b * c)).transform_point(&p), 1e-12));
        prop_assert!(close(&(a * a.inverse()).transform_point(&p), &p, 1e-12));
        prop_assert!(close(&(a.inverse() * a).transform_point(&p), &p, 1e-12));
        prop_assert!(close(&(a * b).inverse().transform_point(&p), &(b.inverse() * a.inverse()).transform_point(&p), 1e-12));
        prop_assert!(close(&a.inverse().transform_point(&a.transform_point(&p)), &p, 1e-12));
        // The centre maps to the camera origin; it is the inverse's translation.
        prop_assert!(a.transform_point(&a.center()).norm() < 1e-12 * (1.0 + a.translation.norm()));
        prop_assert!(close(&a.center(), &a.inverse().translation, 1e-12));
        // [R | t] applied to homogeneous p.
        let m = a.to_matrix3x4();
        prop_assert!(close(&(m * p.push(1.0)), &a.transform_point(&p), 1e-12));
        // COLMAP round trip: qvec (w, x, y, z), tvec.
        let back = Rigid3::from_colmap(a.qvec_wxyz(), a.tvec());
        prop_assert!(rotation_angle_between(&back.rotation, &a.rotation) < 1e-12);
        prop_assert_eq!(back.translation, a.translation);
    }

    #[test]
    fn sim_group_identities(a in sim(), b in sim(), p in v3()) {
        let p = Vector3::from(p);
        prop_assert!(close(&a.compose(&b).transform_point(&p), &a.transform_point(&b.transform_point(&p)), 1e-12));
        prop_assert_eq!(a * b, a.compose(&b));
        prop_assert!(close(&a.inverse().transform_point(&a.transform_point(&p)), &p, 1e-10));
        prop_assert!(close(&(a * b).inverse().transform_point(&p), &(b.inverse() * a.inverse()).transform_point(&p), 1e-10));
        prop_assert!((a.inverse().scale * a.scale - 1.0).abs() < 1e-15);
    }

    #[test]
    fn sim_transform_pose_keeps_projections(s in sim(), pose in rigid(), x in v3()) {
        let x = Vector3::from(x);
        let new_pose = s.transform_pose(&pose);
        // The camera sees S(x) in the new world where it saw x in the old one, scaled by s.
        let old_cam = pose.transform_point(&x);
        let new_cam = new_pose.transform_point(&s.transform_point(&x));
        prop_assert!(close(&new_cam, &(old_cam * s.scale), 1e-10), "{:?} vs {:?}", new_cam, old_cam * s.scale);
        prop_assert!(close(&new_pose.center(), &s.transform_point(&pose.center()), 1e-10));
    }

    #[test]
    fn umeyama_recovers_exact_sim3(truth in sim(), seed in 0u64..1000, n in 3usize..40) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let src: Vec<Vector3<f64>> = (0..n).map(|_| Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0))).collect();
        let dst: Vec<Vector3<f64>> = src.iter().map(|p| truth.transform_point(p)).collect();
        let est = Sim3::umeyama(&src, &dst, true).unwrap();
        prop_assert!((est.scale / truth.scale - 1.0).abs() < 1e-9);
        prop_assert!(rotation_angle_between(&est.rotation, &truth.rotation) < 1e-9);
        prop_assert!((est.translation - truth.translation).norm() < 1e-9 * (1.0 + truth.translation.norm()));
        // Rigid version on rigid data.
        let rigid_truth = Sim3::new(1.0, truth.rotation, truth.translation);
        let dst: Vec<Vector3<f64>> = src.iter().map(|p| rigid_truth.transform_point(p)).collect();
        let est = Sim3::umeyama(&src, &dst, false).unwrap();
        prop_assert_eq!(est.scale, 1.0);
        prop_assert!(rotation_angle_between(&est.rotation, &truth.rotation) < 1e-9);
        prop_assert!((est.translation - truth.translation).norm() < 1e-9 * (1.0 + truth.translation.norm()));
    }
}

/// Sum of squared alignment residuals.
fn cost(s: &Sim3, src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> f64 {
    src.iter()
        .zip(dst)
        .map(|(a, b)| (s.transform_point(a) - b).norm_squared())
        .sum()
}

#[test]
fn umeyama_with_noise_is_the_least_squares_optimum() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let truth = Sim3::new(
        2.5,
        rot([0.3, -1.0, 0.5], 1.1),
        Vector3::new(1.0, -2.0, 0.5),
    );
    let src: Vec<Vector3<f64>> = (0..500)
        .map(|_| {
            Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            )
        })
        .collect();
    let sigma = 0.01;
    let dst: Vec<Vector3<f64>> = src
        .iter()
        .map(|p| {
            // Zero-mean uniform noise with standard deviation sigma per axis.
            let n = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            truth.transform_point(p) + n * (sigma * 3f64.sqrt())
        })
        .collect();
    let est = Sim3::umeyama(&src, &dst, true).unwrap();
    // Close to the truth at the noise level (500 points of spread ~1.7: errors ~ sigma/sqrt(n)).
    assert!(
        (est.scale / truth.scale - 1.0).abs() < 1e-3,
        "scale {}",
        est.scale
    );
    assert!(rotation_angle_between(&est.rotation, &truth.rotation) < 1e-3);
    assert!((est.translation - truth.translation).norm() < 5e-3);
    // Mean squared residual matches 3 sigma² (the fit absorbs only 7 of 1500 degrees of freedom).
    let c = cost(&est, &src, &dst);
    let msr = c / 500.0;
    assert!(
        (msr / (3.0 * sigma * sigma) - 1.0).abs() < 0.15,
        "msr {msr}"
    );
    // Least squares: every small perturbation of the 7 parameters increases the cost.
    assert!(c <= cost(&truth, &src, &dst));
    let eps = 1e-4;
    for k in 0..7 {
        for sign in [-1.0, 1.0] {
            let mut p = est;
            match k {
                0 => p.scale *= 1.0 + sign * eps,
                1..=3 => {
                    let mut axis = [0.0; 3];
                    axis[k - 1] = 1.0;
                    p.rotation = rot(axis, sign * eps) * p.rotation;
                }
                _ => p.translation[k - 4] += sign * eps,
            }
            assert!(
                cost(&p, &src, &dst) > c,
                "perturbation {k} {sign} lowers the cost"
            );
        }
    }
}

#[test]
fn umeyama_rejects_degenerate_input() {
    let a = Vector3::new(1.0, 2.0, 3.0);
    let d = Vector3::new(0.5, -1.0, 2.0);
    let line: Vec<_> = (0..5).map(|i| a + d * i as f64).collect();
    assert!(Sim3::umeyama(&line, &line, true).is_none(), "collinear");
    let same = vec![a; 5];
    assert!(Sim3::umeyama(&same, &same, true).is_none(), "coincident");
    let tri = vec![a, a + d, a + Vector3::new(0.0, 1.0, 0.0)];
    assert!(
        Sim3::umeyama(&tri, &tri, true).is_some(),
        "three points suffice"
    );
    assert!(
        Sim3::umeyama(&tri[..2], &tri[..2], true).is_none(),
        "two points"
    );
    assert!(
        Sim3::umeyama(&tri, &tri[..2], true).is_none(),
        "length mismatch"
    );
    let mut bad = tri.clone();
    bad[1].x = f64::NAN;
    assert!(Sim3::umeyama(&bad, &tri, true).is_none(), "NaN");
    let collapsed = vec![Vector3::zeros(); 3];
    assert!(
        Sim3::umeyama(&tri, &collapsed, true).is_none(),
        "target collapsed to a point"
    );
    // A planar configuration is fine (rotation still determined, reflection handled).
    let planar: Vec<_> = (0..6)
        .map(|i| Vector3::new((i % 3) as f64, (i / 3) as f64, 0.0))
        .collect();
    let truth = Sim3::new(0.7, rot([1.0, 1.0, 0.0], 2.0), Vector3::new(3.0, 0.0, -1.0));
    let dst: Vec<_> = planar.iter().map(|p| truth.transform_point(p)).collect();
    let est = Sim3::umeyama(&planar, &dst, true).unwrap();
    assert!(rotation_angle_between(&est.rotation, &truth.rotation) < 1e-9);
    assert!((est.scale - 0.7).abs() < 1e-12);
}

#[test]
fn colmap_conventions() {
    // 90° about z: x_cam = R x_world + t.
    let q = [
        std::f64::consts::FRAC_1_SQRT_2,
        0.0,
        0.0,
        std::f64::consts::FRAC_1_SQRT_2,
    ];
    let pose = Rigid3::from_colmap(q, [1.0, 2.0, 3.0]);
    let p = pose.transform_point(&Vector3::new(1.0, 0.0, 0.0));
    assert!((p - Vector3::new(1.0, 3.0, 3.0)).norm() < 1e-15);
    assert!((pose.center() - Vector3::new(-2.0, 1.0, -3.0)).norm() < 1e-15);
    // Unnormalised quaternions are normalised (COLMAP normalises on read).
    let pose2 = Rigid3::from_colmap([2.0 * q[0], 0.0, 0.0, 2.0 * q[3]], [0.0; 3]);
    assert!(rotation_angle_between(&pose2.rotation, &pose.rotation) < 1e-15);
    assert_eq!(Rigid3::identity().qvec_wxyz(), [1.0, 0.0, 0.0, 0.0]);
    assert_eq!(Rigid3::default(), Rigid3::identity());
}

#[test]
fn rotation_angles() {
    let a = rot([0.0, 0.0, 1.0], 0.3);
    let b = rot([0.0, 0.0, 1.0], 1.0);
    assert!((rotation_angle_between(&a, &b) - 0.7).abs() < 1e-15);
    assert!((rotation_angle_between(&b, &a) - 0.7).abs() < 1e-15);
    let tiny = rot([1.0, 2.0, 3.0], 1e-12);
    assert!((rotation_angle_between(&UnitQuaternion::identity(), &tiny) - 1e-12).abs() < 1e-24);
    // q and -q are the same rotation.
    let neg = UnitQuaternion::new_unchecked(-b.into_inner());
    assert!(rotation_angle_between(&b, &neg) < 1e-15);
    let pi = rot([0.0, 1.0, 0.0], std::f64::consts::PI);
    assert!(
        (rotation_angle_between(&UnitQuaternion::identity(), &pi) - std::f64::consts::PI).abs()
            < 1e-15
    );
}
