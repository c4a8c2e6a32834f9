//! Model comparison and ground-truth evaluation on hand-built reconstructions with known answers.

use endosfm_colmap::{Image, Point2D, Reconstruction, TrackElement};
use endosfm_eval::{compare, evaluate_ground_truth, AlignOptions, Segment};
use endosfm_geometry::{Camera, CameraModelId, Rigid3, Sim3};
use nalgebra::{UnitQuaternion, Vector3};

/// Cameras moving along a gently curving tube, looking down it, with points on the tube wall,
/// every point observed by every camera that sees it in front.
fn tube_model(frames: std::ops::Range<usize>, world: &Sim3) -> Reconstruction {
    let camera = Camera::new(
        CameraModelId::Pinhole,
        640,
        480,
        vec![400.0, 400.0, 320.0, 240.0],
    )
    .unwrap();
    let mut rec = Reconstruction::new();
    rec.add_camera(1, camera.clone());
    let points: Vec<Vector3<f64>> = (0..200)
        .map(|i| {
            let a = i as f64 * 0.7;
            Vector3::new(a.cos(), a.sin(), 0.05 * i as f64)
        })
        .collect();
    let mut observations: Vec<Vec<TrackElement>> = vec![Vec::new(); points.len()];
    for k in frames {
        let t = k as f64;
        let world_from_cam = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.02 * t, 0.01 * t, 0.03 * t),
            Vector3::new(0.1 * (0.3 * t).sin(), 0.1 * (0.2 * t).cos(), 0.1 * t),
        );
        let cam_from_world = world.transform_pose(&world_from_cam.inverse());
        let mut points2d = Vec::new();
        for (j, p) in points.iter().enumerate() {
            if let Some(uv) =
                camera.project(&cam_from_world.transform_point(&world.transform_point(p)))
            {
                observations[j].push(TrackElement {
                    image_id: k as u32 + 1,
                    point2d_idx: points2d.len() as u32,
                });
                points2d.push(Point2D::new(uv.x, uv.y));
            }
        }
        rec.add_image(Image::new(
            k as u32 + 1,
            1,
            format!("frame_{k:06}.png"),
            points2d,
        ))
        .unwrap();
        rec.register_image(k as u32 + 1, cam_from_world).unwrap();
    }
    for (p, track) in points.iter().zip(observations) {
        if track.len() >= 2 {
            rec.add_point3d(world.transform_point(p), [200, 90, 80], track)
                .unwrap();
        }
    }
    rec
}

fn segment(label: &str, model: Reconstruction) -> Segment {
    Segment {
        label: label.into(),
        path: label.into(),
        model,
    }
}

#[test]
fn a_model_compared_with_itself_has_zero_error() {
    let m = tube_model(0..30, &Sim3::identity());
    let c = compare(
        &[segment("0", m.clone())],
        &[segment("0", m)],
        &AlignOptions::default(),
    );
    assert_eq!(c.images_registered_both, 30);
    let s = &c.segments[0];
    let t = s.trajectory.as_ref().unwrap();
    assert!(t.ate_rmse < 1e-12 && t.rot_mean_deg < 1e-9 && (t.alignment_scale - 1.0).abs() < 1e-12);
    assert!(s.cloud_a_to_b_median.unwrap() < 1e-12 && s.cloud_b_to_a_median.unwrap() < 1e-12);
    assert!(s.relative_translation_angle_deg_median.unwrap() < 1e-6);
}

#[test]
fn a_similar_copy_aligns_exactly() {
    let s = Sim3::new(
        3.0,
        UnitQuaternion::from_euler_angles(0.5, -0.2, 1.0),
        Vector3::new(2.0, 1.0, -4.0),
    );
    let a = tube_model(0..30, &s);
    let b = tube_model(0..30, &Sim3::identity());
    let c = compare(
        &[segment("0", a)],
        &[segment("0", b)],
        &AlignOptions::default(),
    );
    let t = c.segments[0].trajectory.as_ref().unwrap();
    assert!(
        (t.alignment_scale - 1.0 / 3.0).abs() < 1e-9,
        "{}",
        t.alignment_scale
    );
    assert!(t.ate_rmse < 1e-9 && t.rot_mean_deg < 1e-6);
    assert!(c.segments[0].cloud_a_to_b_median.unwrap() < 1e-9);
}

#[test]
fn segments_are_matched_to_the_segment_sharing_most_images() {
    // A: frames 0..20 and 25..50; B: frames 0..30 and 30..50 in another frame each.
    let s1 = Sim3::new(
        2.0,
        UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        Vector3::new(1.0, 0.0, 0.0),
    );
    let s2 = Sim3::new(
        0.5,
        UnitQuaternion::from_euler_angles(-0.4, 0.0, 0.9),
        Vector3::new(0.0, 3.0, 1.0),
    );
    let a = [
        segment("0", tube_model(0..20, &Sim3::identity())),
        segment("1", tube_model(25..50, &s1)),
    ];
    let b = [
        segment("0", tube_model(0..30, &s2)),
        segment("1", tube_model(30..50, &Sim3::identity())),
    ];
    let c = compare(&a, &b, &AlignOptions::default());
    assert_eq!(c.images_registered_a, 45);
    assert_eq!(c.images_registered_b, 50);
    assert_eq!(c.images_registered_both, 45);
    assert_eq!(c.segments.len(), 2);
    assert_eq!(
        (
            c.segments[0].a.as_str(),
            c.segments[0].b.as_str(),
            c.segments[0].shared_images
        ),
        ("0", "0", 20)
    );
    assert_eq!(
        (
            c.segments[1].a.as_str(),
            c.segments[1].b.as_str(),
            c.segments[1].shared_images
        ),
        ("1", "1", 20)
    );
    for seg in &c.segments {
        let t = seg.trajectory.as_ref().unwrap();
        assert!(t.ate_rmse < 1e-9 && t.rot_mean_deg < 1e-6, "{seg:?}");
    }
    let text = endosfm_eval::report::comparison_table(&c, "ours", "colmap");
    assert!(text.contains("both 45"), "{text}");
}

#[test]
fn ground_truth_evaluation_counts_frames_and_segments() {
    let truth = tube_model(0..50, &Sim3::identity());
    let s = Sim3::new(
        0.2,
        UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
        Vector3::new(0.0, 0.0, 5.0),
    );
    let estimate = [
        segment("0", tube_model(0..30, &s)),
        segment("1", tube_model(35..45, &Sim3::identity())),
    ];
    let r = evaluate_ground_truth(&estimate, &truth, &AlignOptions::default());
    assert_eq!(r.ground_truth_frames, 50);
    assert_eq!(r.registered_frames, 40);
    assert!((r.registered_fraction - 0.8).abs() < 1e-12);
    assert_eq!(r.largest_segment_frames, 30);
    assert!((r.largest_segment_fraction - 0.6).abs() < 1e-12);
    assert_eq!(r.segments.len(), 2);
    assert!(r.mean_ate_fraction_of_path.unwrap() < 1e-9);
    assert_eq!(r.segments[0].rotation_error_percentiles_deg.len(), 5);
    let text = endosfm_eval::report::ground_truth_table(&r);
    assert!(text.contains("registered 40/50 frames (80.0%)"), "{text}");
}
