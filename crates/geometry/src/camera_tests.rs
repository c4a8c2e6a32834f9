//! Tests of `camera.rs`: round trips, Jacobians against finite differences, domains, strings.

use super::*;
use nalgebra::{Vector2, Vector3};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

const ENDOMAPPER: &str = "717.21,717.48,735.36,552.80,-0.13893,-0.0012396,0.00091258,-4.07e-5";

fn endomapper() -> Camera {
    Camera::from_params_str("OPENCV_FISHEYE", 1440, 1080, ENDOMAPPER).unwrap()
}

/// One realistic calibration per supported model, plus variants with the other distortion signs.
fn test_cameras() -> Vec<Camera> {
    use CameraModelId as M;
    let c = |m, p: &[f64]| Camera::new(m, 640, 480, p.to_vec()).unwrap();
    vec![
        c(M::SimplePinhole, &[500.0, 320.0, 240.0]),
        c(M::Pinhole, &[500.0, 510.0, 321.5, 239.25]),
        c(M::SimpleRadial, &[500.0, 320.0, 240.0, -0.1]),
        c(M::SimpleRadial, &[500.0, 320.0, 240.0, 0.08]),
        c(M::Radial, &[500.0, 320.0, 240.0, -0.1, 0.02]),
        c(M::Radial, &[500.0, 320.0, 240.0, 0.05, -0.01]),
        c(
            M::OpenCv,
            &[500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.0005],
        ),
        c(
            M::OpenCv,
            &[480.0, 470.0, 330.0, 250.0, 0.1, -0.02, -0.002, 0.001],
        ),
        endomapper(),
        c(
            M::OpenCvFisheye,
            &[300.0, 301.0, 320.0, 240.0, 0.05, 0.01, -0.002, 0.0001],
        ),
        c(
            M::FullOpenCv,
            &[
                500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.0005, 0.01, 0.1, 0.01, 0.001,
            ],
        ),
        c(
            M::FullOpenCv,
            &[
                500.0, 505.0, 320.0, 240.0, 0.3, 0.01, -0.001, 0.0008, 0.002, 0.4, 0.02, 0.0,
            ],
        ),
    ]
}

/// Largest angle used in the tests: inside the monotone region (conditioning of the inverse
/// degrades towards its edge) and at most 80° for perspective models (pixels explode at 90°).
fn test_angle_limit(cam: &Camera) -> f64 {
    let lim = cam.max_valid_angle().unwrap();
    let cap = if cam.model == CameraModelId::OpenCvFisheye {
        1.55
    } else {
        80f64.to_radians()
    };
    (0.9 * lim).min(cap)
}

fn direction(theta: f64, phi: f64, depth: f64) -> Vector3<f64> {
    Vector3::new(
        theta.sin() * phi.cos(),
        theta.sin() * phi.sin(),
        theta.cos(),
    ) * depth
}

/// Central difference with one Richardson step (error O(h⁴)).
fn derivative(f: impl Fn(f64) -> Vector2<f64>, x: f64, h: f64) -> Vector2<f64> {
    let d = |h: f64| (f(x + h) - f(x - h)) / (2.0 * h);
    (4.0 * d(0.5 * h) - d(h)) / 3.0
}

/// Relative error below 1e-6 per column; columns smaller than 1e-6 of the whole Jacobian (e.g.
/// `d/dZ` on the optical axis) are held to the absolute 1e-12 |J| that finite differences resolve.
fn assert_col_close(analytic: Vector2<f64>, numeric: Vector2<f64>, whole: f64, what: &str) {
    let scale = analytic.amax().max(numeric.amax()).max(1e-6 * whole);
    let err = (analytic - numeric).amax();
    assert!(
        err <= 1e-6 * scale || (scale == 0.0 && err == 0.0),
        "{what}: analytic {analytic:?} numeric {numeric:?} rel err {}",
        err / scale
    );
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 2000,
        rng_seed: RngSeed::Fixed(0x5eed_0e11),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn project_unproject_round_trip(which in 0usize..12, frac in 0.0f64..1.0, phi in 0.0f64..6.3, depth in 0.01f64..100.0) {
        let cam = &test_cameras()[which];
        let theta = frac * test_angle_limit(cam);
        let p = direction(theta, phi, depth);
        prop_assert!(cam.is_in_valid_domain(&p));
        let uv = cam.project(&p).unwrap();
        let ray = cam.unproject(&uv);
        prop_assert!(ray.is_some(), "{} {:?}: no ray for {:?} at theta {}", cam.model, cam.params, uv, theta);
        let ray = ray.unwrap();
        let err = (ray - p.normalize()).norm();
        prop_assert!(err < 1e-10, "{}: ray error {} at theta {}", cam.model, err, theta);
        // 1e-10 px for pixels in or near the image; far outside (80° through a strong radial
        // distortion lands at 5e4 px) a few ulps of the coordinate itself.
        let uv2 = cam.project(&ray).unwrap();
        let tol = 1e-10 * (1.0 + uv.norm() / 1e4);
        prop_assert!((uv2 - uv).norm() < tol, "{}: pixel error {} at {:?}", cam.model, (uv2 - uv).norm(), uv);
    }

    #[test]
    fn unproject_project_round_trip_over_image(which in 0usize..12, u in 0.0f64..640.0, v in 0.0f64..480.0) {
        let cam = &test_cameras()[which];
        // Pixels whose ray is valid must reproject to themselves within 1e-10 px.
        if let Some(ray) = cam.unproject(&Vector2::new(u, v)) {
            prop_assert!((ray.norm() - 1.0).abs() < 1e-14);
            let uv = cam.project(&ray).unwrap();
            prop_assert!((uv - Vector2::new(u, v)).norm() < 1e-10, "{}: {}", cam.model, (uv - Vector2::new(u, v)).norm());
        }
    }

    #[test]
    fn jacobian_wrt_point_matches_finite_differences(which in 0usize..12, frac in 0.0f64..1.0, phi in 0.0f64..6.3, depth in 0.1f64..10.0) {
        let cam = &test_cameras()[which];
        let p = direction(frac * test_angle_limit(cam), phi, depth);
        let jac = cam.project_with_jacobians(&p).unwrap();
        prop_assert_eq!(jac.uv, cam.project(&p).unwrap());
        let lim = test_angle_limit(cam).min(70f64.to_radians());
        let p = direction(frac * lim, phi, depth);
        let jac = cam.project_with_jacobians(&p).unwrap();
        for i in 0..3 {
            let h = 1e-3 * p.norm();
            let num = derivative(|t| { let mut q = p; q[i] += t; cam.project(&q).unwrap() }, 0.0, h);
            assert_col_close(jac.d_point.column(i).into_owned(), num, jac.d_point.amax(), &format!("{} d/dp{}", cam.model, i));
        }
    }

    #[test]
    fn jacobian_wrt_params_matches_finite_differences(which in 0usize..12, frac in 0.0f64..1.0, phi in 0.0f64..6.3) {
        let cam = &test_cameras()[which];
        // From 15°: closer to the axis the high-order columns are below finite-difference noise.
        let lim = test_angle_limit(cam).min(60f64.to_radians());
        let theta = 15f64.to_radians() + frac * (lim - 15f64.to_radians());
        let p = direction(theta, phi, 2.0);
        let jac = cam.project_with_jacobians(&p).unwrap();
        for j in 0..cam.params.len() {
            // Distortion coefficients multiply up to s³: a smaller step keeps FULL_OPENCV's
            // denominator terms in the range where the Richardson difference is accurate.
            let h = if j < 4 { 1e-3 * cam.params[j].abs().max(1.0) } else { 1e-4 };
            let num = derivative(|t| { let mut c = cam.clone(); c.params[j] += t; c.project(&p).unwrap() }, 0.0, h);
            assert_col_close(jac.d_params.column(j).into_owned(), num, jac.d_params.amax(), &format!("{} d/d{}", cam.model, cam.model.param_names()[j]));
        }
        for j in cam.params.len()..16 {
            prop_assert_eq!(jac.d_params.column(j).amax(), 0.0);
        }
    }

    #[test]
    fn rescaled_and_cropped_cameras_project_consistently(which in 0usize..12, frac in 0.0f64..1.0, phi in 0.0f64..6.3, s in 0.25f64..4.0, sy_extra in 0.8f64..1.25, x0 in -50.0f64..50.0, y0 in -50.0f64..50.0) {
        let cam = &test_cameras()[which];
        let p = direction(frac * test_angle_limit(cam), phi, 3.0);
        let uv = cam.project(&p).unwrap();
        // A single focal length cannot represent anisotropic scaling, so only two-focal models get it.
        let sy = if cam.model.has_single_focal() { s } else { s * sy_extra };
        let w = (640.0 * s).round() as u64;
        let h = (480.0 * sy).round() as u64;
        let big = cam.rescaled(s, sy, w, h);
        prop_assert_eq!((big.width, big.height), (w, h));
        let uv_big = big.project(&p).unwrap();
        prop_assert!((uv_big - Vector2::new(s * uv.x, sy * uv.y)).norm() < 1e-9 * (1.0 + uv.norm() * s));
        let ray = big.unproject(&uv_big).unwrap();
        prop_assert!((ray - p.normalize()).norm() < 1e-9);
        let crop = cam.cropped(x0, y0, 320, 240);
        prop_assert_eq!((crop.width, crop.height), (320, 240));
        let uv_crop = crop.project(&p).unwrap();
        prop_assert!((uv_crop - (uv - Vector2::new(x0, y0))).norm() < 1e-9);
        prop_assert!((crop.unproject(&uv_crop).unwrap() - p.normalize()).norm() < 1e-9);
    }

    #[test]
    fn params_string_round_trips_exactly(vals in proptest::collection::vec(-1e6f64..1e6, 8), tiny in -1e-12f64..1e-12) {
        let mut params = vals;
        params[7] = tiny;
        let cam = Camera::new(CameraModelId::OpenCv, 100, 80, params).unwrap();
        let s = cam.params_string();
        let back = Camera::from_params_str("OPENCV", 100, 80, &s).unwrap();
        prop_assert_eq!(back, cam);
    }
}

#[test]
fn endomapper_fisheye_round_trips_at_85_degrees() {
    let cam = endomapper();
    // θd'(θ) = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸ stays positive up to 90° for this scope
    // (its minimum on [0°, 90°] is 0.0164 at 90°), so every ray in front of the camera is valid.
    assert_eq!(cam.max_valid_angle(), Some(std::f64::consts::FRAC_PI_2));
    let k = [-0.13893, -0.0012396, 0.00091258, -4.07e-5];
    for deg in [0.0f64, 1e-7, 1.0, 30.0, 60.0, 80.0, 85.0, 88.0, 89.5] {
        for phi in [0.0f64, 0.7, 2.0, 4.0] {
            let p = direction(deg.to_radians(), phi, 5.0);
            let uv = cam.project(&p).unwrap();
            let ray = cam.unproject(&uv).unwrap();
            assert!(
                (ray - p.normalize()).norm() < 1e-10,
                "{deg}°: {}",
                (ray - p.normalize()).norm()
            );
            assert!((cam.project(&ray).unwrap() - uv).norm() < 1e-10);
        }
    }
    // Independent evaluation of the published formula at 85°, phi = 0.
    let th = 85f64.to_radians();
    let thd =
        th * (1.0 + k[0] * th.powi(2) + k[1] * th.powi(4) + k[2] * th.powi(6) + k[3] * th.powi(8));
    let uv = cam.project(&direction(th, 0.0, 1.0)).unwrap();
    assert!((uv.x - (717.21 * thd + 735.36)).abs() < 1e-9 && (uv.y - 552.80).abs() < 1e-9);
    assert!(cam.is_in_valid_domain(&direction(89.9f64.to_radians(), 0.3, 1.0)));
    assert!(cam.project(&Vector3::new(0.1, 0.1, -1.0)).is_none());
    assert!(cam.project(&Vector3::new(0.1, 0.1, 0.0)).is_none());
    // A pixel beyond the image of the 90° circle (θd(90°) = 1.0397) has no ray.
    assert!(cam
        .unproject(&Vector2::new(735.36 + 717.21 * 1.03, 552.8))
        .is_some());
    assert!(cam
        .unproject(&Vector2::new(735.36 + 717.21 * 1.05, 552.8))
        .is_none());
}

#[test]
fn fisheye_domain_ends_at_turning_point() {
    // k1 = -0.2 alone: θd' = 1 - 0.6 θ², zero at θ = √(5/3) (73.97°).
    let cam = Camera::new(
        CameraModelId::OpenCvFisheye,
        640,
        480,
        vec![300.0, 300.0, 320.0, 240.0, -0.2, 0.0, 0.0, 0.0],
    )
    .unwrap();
    let lim = (5.0f64 / 3.0).sqrt();
    assert!((cam.max_valid_angle().unwrap() - lim).abs() < 1e-12);
    assert!(cam.project(&direction(lim - 1e-6, 0.3, 1.0)).is_some());
    assert!(cam.project(&direction(lim + 1e-6, 0.3, 1.0)).is_none());
    let p = direction(lim - 0.01, 1.0, 1.0);
    let ray = cam.unproject(&cam.project(&p).unwrap()).unwrap();
    assert!((ray - p.normalize()).norm() < 1e-10);
    let rd_max = lim * (1.0 - 0.2 * lim * lim);
    assert!(cam
        .unproject(&Vector2::new(320.0 + 300.0 * rd_max * 1.0001, 240.0))
        .is_none());
}

#[test]
fn fisheye_optical_axis_is_finite_and_exact() {
    let cam = endomapper();
    let p = Vector3::new(0.0, 0.0, 2.0);
    let j = cam.project_with_jacobians(&p).unwrap();
    assert_eq!(j.uv, Vector2::new(735.36, 552.80));
    let expect = Matrix2x3::new(717.21 / 2.0, 0.0, 0.0, 0.0, 717.48 / 2.0, 0.0);
    assert!((j.d_point - expect).amax() < 1e-12, "{:?}", j.d_point);
    assert!(j.d_params.iter().all(|v| v.is_finite()));
    assert_eq!(
        cam.unproject(&Vector2::new(735.36, 552.80)).unwrap(),
        Vector3::z()
    );
    // Just off the axis the closed form and the series must agree smoothly.
    for r in [1e-12, 1e-9, 1e-8, 1.0001e-8, 1e-7, 1e-5] {
        let p = Vector3::new(r, 0.0, 1.0);
        let j = cam.project_with_jacobians(&p).unwrap();
        let expect = Matrix2x3::new(717.21, 0.0, -717.21 * r, 0.0, 717.48, 0.0);
        assert!((j.d_point - expect).amax() < 1e-6, "r {r}: {:?}", j.d_point);
        assert!((j.uv.x - (735.36 + 717.21 * r)).abs() < 1e-9);
    }
}

#[test]
fn radial_domain_ends_where_distortion_turns_back() {
    // SIMPLE_RADIAL: r_d = r (1 + k r²) turns at r² = -1/(3k).
    let cam = Camera::new(
        CameraModelId::SimpleRadial,
        640,
        480,
        vec![500.0, 320.0, 240.0, -0.1],
    )
    .unwrap();
    let r_max = (1.0f64 / 0.3).sqrt();
    assert!((cam.max_valid_angle().unwrap() - r_max.atan()).abs() < 1e-12);
    assert!(cam
        .project(&Vector3::new(r_max * 0.999, 0.0, 1.0))
        .is_some());
    assert!(cam
        .project(&Vector3::new(r_max * 1.001, 0.0, 1.0))
        .is_none());
    assert!(cam
        .img_from_cam(&Vector2::new(0.0, r_max * 1.001))
        .is_none());
    // The image of the turning circle is the largest reachable radius; beyond it: no ray.
    let rd_max = r_max * (1.0 - 0.1 * r_max * r_max);
    assert!(cam
        .cam_from_img(&Vector2::new(320.0 + 500.0 * rd_max * 0.999, 240.0))
        .is_some());
    assert!(cam
        .cam_from_img(&Vector2::new(320.0 + 500.0 * rd_max * 1.001, 240.0))
        .is_none());
    // RADIAL with k1 > 0, k2 < 0: 1 + 3 k1 s + 5 k2 s² = 0 at the positive root.
    let (k1, k2) = (0.05f64, -0.01f64);
    let cam = Camera::new(
        CameraModelId::Radial,
        640,
        480,
        vec![500.0, 320.0, 240.0, k1, k2],
    )
    .unwrap();
    let s = (-3.0 * k1 - (9.0 * k1 * k1 - 20.0 * k2).sqrt()) / (10.0 * k2);
    assert!((cam.max_valid_angle().unwrap() - s.sqrt().atan()).abs() < 1e-12);
    // A non-monotone dip that recovers still ends the domain at its first turning point:
    // 1 + 3k1 s + 5k2 s² with k1 = -0.5, k2 = 0.1 is negative on (1, 2) and positive beyond.
    let cam = Camera::new(
        CameraModelId::Radial,
        640,
        480,
        vec![500.0, 320.0, 240.0, -0.5, 0.1],
    )
    .unwrap();
    assert!(
        cam.project(&Vector3::new(1.6, 0.0, 1.0)).is_none(),
        "s = 2.56 is past the fold"
    );
    assert!(cam.project(&Vector3::new(0.9, 0.0, 1.0)).is_some());
    // No distortion: the whole front half-space.
    let cam = Camera::default_guess(CameraModelId::Pinhole, 640, 480);
    assert_eq!(cam.max_valid_angle(), Some(std::f64::consts::FRAC_PI_2));
    assert!(cam.project(&Vector3::new(1e6, 0.0, 1.0)).is_some());
}

#[test]
fn pinhole_projection_is_exact() {
    let cam = Camera::from_params_str("PINHOLE", 640, 480, "500, 510, 320.5, 240.5").unwrap();
    let uv = cam.project(&Vector3::new(1.0, -2.0, 4.0)).unwrap();
    assert_eq!(uv, Vector2::new(500.0 * 0.25 + 320.5, 510.0 * -0.5 + 240.5));
    assert_eq!(cam.cam_from_img(&uv).unwrap(), Vector2::new(0.25, -0.5));
    let cam = Camera::from_params_str("SIMPLE_PINHOLE", 640, 480, "500,320,240").unwrap();
    assert_eq!(
        cam.project(&Vector3::new(0.0, 0.0, 1.0)).unwrap(),
        Vector2::new(320.0, 240.0)
    );
    assert_eq!(cam.focal_lengths(), (500.0, 500.0));
    assert_eq!(cam.principal_point(), (320.0, 240.0));
    assert_eq!(cam.mean_focal_length(), 500.0);
}

#[test]
fn opencv_matches_colmap_formula() {
    // Independent evaluation of COLMAP's OpenCVCameraModel::Distortion at one point.
    let p = [500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.0005];
    let cam = Camera::new(CameraModelId::OpenCv, 640, 480, p.to_vec()).unwrap();
    let (u, v) = (0.3, -0.2);
    let (k1, k2, p1, p2) = (p[4], p[5], p[6], p[7]);
    let r2 = u * u + v * v;
    let radial = k1 * r2 + k2 * r2 * r2;
    let du = u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u);
    let dv = v * radial + 2.0 * p2 * u * v + p1 * (r2 + 2.0 * v * v);
    let uv = cam.img_from_cam(&Vector2::new(u, v)).unwrap();
    assert!((uv - Vector2::new(500.0 * (u + du) + 320.0, 510.0 * (v + dv) + 240.0)).norm() < 1e-12);
    // FULL_OPENCV: COLMAP's rational radial term.
    let q = [
        500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.0005, 0.01, 0.1, 0.01, 0.001,
    ];
    let cam = Camera::new(CameraModelId::FullOpenCv, 640, 480, q.to_vec()).unwrap();
    let (k3, k4, k5, k6) = (q[8], q[9], q[10], q[11]);
    let r4 = r2 * r2;
    let r6 = r4 * r2;
    let radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
    let du = u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u) - u;
    let dv = v * radial + 2.0 * p2 * u * v + p1 * (r2 + 2.0 * v * v) - v;
    let uv = cam.img_from_cam(&Vector2::new(u, v)).unwrap();
    assert!((uv - Vector2::new(500.0 * (u + du) + 320.0, 510.0 * (v + dv) + 240.0)).norm() < 1e-12);
}

#[test]
fn parameter_strings_parse_and_fail_clearly() {
    let cam = endomapper();
    assert_eq!(cam.model, CameraModelId::OpenCvFisheye);
    assert_eq!(
        cam.params,
        vec![717.21, 717.48, 735.36, 552.80, -0.13893, -0.0012396, 0.00091258, -4.07e-5]
    );
    assert_eq!(
        cam.params_string(),
        "717.21000000000004,717.48000000000002,735.36000000000001,552.79999999999995,-0.13893,-0.0012396,0.00091257999999999997,-4.07e-05"
    );
    assert_eq!(
        Camera::from_params_str("opencv_fisheye", 1440, 1080, &cam.params_string()).unwrap(),
        cam
    );

    let err = Camera::from_params_str("KANNALA", 10, 10, "1,2,3").unwrap_err();
    assert!(matches!(err, CameraError::UnknownModel(_)));
    assert!(err.to_string().contains("KANNALA"));

    let err = Camera::from_params_str("PINHOLE", 10, 10, "1,2,3").unwrap_err();
    assert_eq!(
        err,
        CameraError::WrongParamCount {
            model: CameraModelId::Pinhole,
            expected: 4,
            got: 3
        }
    );
    assert_eq!(
        err.to_string(),
        "camera model PINHOLE takes 4 parameters (fx,fy,cx,cy), got 3"
    );

    let err = Camera::from_params_str("PINHOLE", 10, 10, "").unwrap_err();
    assert!(matches!(err, CameraError::WrongParamCount { got: 0, .. }));

    let err = Camera::from_params_str("PINHOLE", 10, 10, "1,2,abc,4").unwrap_err();
    assert_eq!(
        err.to_string(),
        "camera parameter 2 ('cx') of PINHOLE is not a number: 'abc'"
    );

    let err = Camera::from_params_str("PINHOLE", 10, 10, "1,2,3,4,").unwrap_err();
    assert!(
        matches!(err, CameraError::BadParam { index: 4, ref text, .. } if text.is_empty()),
        "{err}"
    );

    let err = Camera::from_params_str("SIMPLE_PINHOLE", 10, 10, "1,nan,3").unwrap_err();
    assert!(
        matches!(
            err,
            CameraError::NonFiniteParam {
                index: 1,
                name: "cx",
                ..
            }
        ),
        "{err}"
    );

    let err = Camera::new(CameraModelId::FullOpenCv, 10, 10, vec![0.0; 8]).unwrap_err();
    assert!(err.to_string().contains("12 parameters"));
}

#[test]
fn validate_range_checks_size_focal_lengths_and_principal_point() {
    assert_eq!(endomapper().validate(), Ok(()));
    for m in [
        CameraModelId::SimpleRadial,
        CameraModelId::OpenCvFisheye,
        CameraModelId::Fov,
    ] {
        assert_eq!(Camera::default_guess(m, 640, 480).validate(), Ok(()));
    }
    let pinhole = |p: [f64; 4]| Camera::new(CameraModelId::Pinhole, 640, 480, p.to_vec()).unwrap();
    // The principal point may lie on the image border.
    assert_eq!(pinhole([240.0, 240.0, 0.0, 480.0]).validate(), Ok(()));
    let err = pinhole([-240.0, 240.0, 240.0, 240.0])
        .validate()
        .unwrap_err();
    assert_eq!(err.to_string(), "focal length fx = -240 must be positive");
    let err = pinhole([240.0, 0.0, 240.0, 240.0]).validate().unwrap_err();
    assert_eq!(err.to_string(), "focal length fy = 0 must be positive");
    let err = pinhole([240.0, 240.0, -5000.0, 240.0])
        .validate()
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "principal point cx = -5000 is outside the image (0..640)"
    );
    let err = pinhole([240.0, 240.0, 320.0, 480.5])
        .validate()
        .unwrap_err();
    assert!(
        matches!(
            err,
            CameraError::PrincipalPointOutside {
                name: "cy",
                limit: 480,
                ..
            }
        ),
        "{err}"
    );
    let simple = Camera::new(
        CameraModelId::SimpleRadial,
        640,
        480,
        vec![0.0, 320.0, 240.0, 0.1],
    );
    assert!(matches!(
        simple.unwrap().validate(),
        Err(CameraError::NonPositiveFocalLength { name: "f", .. })
    ));
    let empty = Camera::default_guess(CameraModelId::Pinhole, 0, 480);
    assert_eq!(
        empty.validate().unwrap_err().to_string(),
        "image size 0x480 is empty (width and height must be positive)"
    );
    // Fields set directly (not through `Camera::new`) are checked too.
    let mut nan = pinhole([240.0, 240.0, 320.0, 240.0]);
    nan.params[3] = f64::NAN;
    assert!(matches!(
        nan.validate(),
        Err(CameraError::NonFiniteParam { index: 3, .. })
    ));
    nan.params.pop();
    assert!(matches!(
        nan.validate(),
        Err(CameraError::WrongParamCount { got: 3, .. })
    ));
}

#[test]
fn format_g17_matches_printf() {
    // Expected strings are C's printf("%.17g") output.
    let cases = [
        (717.21, "717.21000000000004"),
        (0.1, "0.10000000000000001"),
        (1.0, "1"),
        (1e-5, "1.0000000000000001e-05"),
        (1e20, "1e+20"),
        (123456789012345678.0, "1.2345678901234568e+17"),
        (-4.07e-5, "-4.07e-05"),
        (0.0001, "0.0001"),
        (1e16, "10000000000000000"),
        (1e17, "1e+17"),
        (5e-324, "4.9406564584124654e-324"),
        (f64::MAX, "1.7976931348623157e+308"),
        (0.5, "0.5"),
        (0.0, "0"),
        (-2.0, "-2"),
    ];
    for (v, s) in cases {
        assert_eq!(format_g17(v), s);
        assert_eq!(s.parse::<f64>().unwrap(), v);
    }
}

#[test]
fn default_guess_follows_colmap() {
    let cam = Camera::default_guess(CameraModelId::OpenCvFisheye, 1440, 1080);
    assert_eq!(
        cam.params,
        vec![1728.0, 1728.0, 720.0, 540.0, 0.0, 0.0, 0.0, 0.0]
    );
    let cam = Camera::default_guess(CameraModelId::SimpleRadial, 640, 480);
    assert_eq!(cam.params, vec![768.0, 320.0, 240.0, 0.0]);
    for &m in CameraModelId::all() {
        assert_eq!(
            Camera::default_guess(m, 10, 20).params.len(),
            m.num_params()
        );
    }
}

#[test]
fn unsupported_or_malformed_cameras_do_not_project() {
    let cam = Camera::default_guess(CameraModelId::Fov, 640, 480);
    assert!(cam.project(&Vector3::new(0.0, 0.0, 1.0)).is_none());
    assert!(cam.unproject(&Vector2::new(1.0, 1.0)).is_none());
    assert_eq!(
        cam.check_projection(),
        Err(CameraError::UnsupportedModel(CameraModelId::Fov))
    );
    let bad = Camera {
        model: CameraModelId::OpenCv,
        width: 1,
        height: 1,
        params: vec![1.0; 3],
    };
    assert!(bad.project(&Vector3::new(0.0, 0.0, 1.0)).is_none());
    assert!(bad
        .project_with_jacobians(&Vector3::new(0.0, 0.0, 1.0))
        .is_none());
    assert!(!bad.is_in_valid_domain(&Vector3::new(0.0, 0.0, 1.0)));
    assert!(bad.check_projection().is_err());
    assert_eq!(bad.focal_lengths(), (1.0, 1.0));
    assert!(endomapper()
        .unproject(&Vector2::new(f64::NAN, 1.0))
        .is_none());
    assert!(endomapper()
        .project(&Vector3::new(f64::NAN, 0.0, 1.0))
        .is_none());
}

#[test]
fn domain_limits_stay_correct_across_many_cameras() {
    // More distinct calibrations than the per-thread limit memo holds, visited twice in turn:
    // k1 alone puts the fisheye fold at θ = 1/√(3|k1|).
    let cams: Vec<Camera> = (0..20)
        .map(|i| {
            let k1 = -0.2 - 0.01 * i as f64;
            Camera::new(
                CameraModelId::OpenCvFisheye,
                640,
                480,
                vec![300.0, 300.0, 320.0, 240.0, k1, 0.0, 0.0, 0.0],
            )
            .unwrap()
        })
        .collect();
    for _ in 0..2 {
        for cam in &cams {
            let lim = (1.0 / (3.0 * -cam.params[4])).sqrt();
            assert!((cam.max_valid_angle().unwrap() - lim).abs() < 1e-12);
            assert!(cam.project(&direction(lim - 1e-7, 0.5, 1.0)).is_some());
            assert!(cam.project(&direction(lim + 1e-7, 0.5, 1.0)).is_none());
        }
    }
    // FULL_OPENCV with a denominator root: D = 1 - 0.5 s vanishes at s = 2 (before g does).
    let cam = Camera::new(
        CameraModelId::FullOpenCv,
        640,
        480,
        vec![
            500.0, 500.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0,
        ],
    )
    .unwrap();
    // r_d = r / (1 - 0.5 r²) is increasing while D > 0, so the limit is the pole at s = 2.
    assert!((cam.max_valid_angle().unwrap() - 2f64.sqrt().atan()).abs() < 1e-12);
    assert!(cam.project(&Vector3::new(1.41, 0.0, 1.0)).is_some());
    assert!(cam.project(&Vector3::new(1.42, 0.0, 1.0)).is_none());
}

#[test]
fn endomapper_jacobians_at_wide_angles() {
    let cam = endomapper();
    for deg in [75.0f64, 80.0, 85.0, 88.0] {
        for phi in [0.3f64, 2.0, 4.5] {
            let p = direction(deg.to_radians(), phi, 1.5);
            let jac = cam.project_with_jacobians(&p).unwrap();
            for i in 0..3 {
                let h = 1e-4 * p.norm();
                let num = derivative(
                    |t| {
                        let mut q = p;
                        q[i] += t;
                        cam.project(&q).unwrap()
                    },
                    0.0,
                    h,
                );
                let what = format!("{deg}° d/dp{i}");
                assert_col_close(
                    jac.d_point.column(i).into_owned(),
                    num,
                    jac.d_point.amax(),
                    &what,
                );
            }
            for j in 0..8 {
                let h = if j < 4 {
                    1e-3 * cam.params[j].abs()
                } else {
                    1e-4
                };
                let num = derivative(
                    |t| {
                        let mut c = cam.clone();
                        c.params[j] += t;
                        c.project(&p).unwrap()
                    },
                    0.0,
                    h,
                );
                let what = format!("{deg}° d/dparam{j}");
                assert_col_close(
                    jac.d_params.column(j).into_owned(),
                    num,
                    jac.d_params.amax(),
                    &what,
                );
            }
        }
    }
}
