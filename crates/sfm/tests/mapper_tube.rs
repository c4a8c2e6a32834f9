//! End-to-end mapper runs on synthetic forward-moving tube problems with exact ground truth.

use endosfm_progress::NoProgress;
use endosfm_sfm::mapper::{EmptyReason, IncrementalMapper, MapperOptions};
use endosfm_sfm::tube::{generate, TubeSpec};

mod common;
use common::{accuracy, poses};

fn check(spec: &TubeSpec) {
    let problem = generate(spec);
    let input = problem.to_input();
    let t = std::time::Instant::now();
    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    eprintln!(
        "mapped in {:.2}s: {:?}",
        t.elapsed().as_secs_f64(),
        out.summaries
    );
    eprintln!("{:?}", out.stats);
    assert_eq!(out.segments.len(), 1, "{:?}", out.empty_reason);
    let seg = &out.segments[0];
    assert_eq!(seg.images.len(), spec.num_frames, "every frame registers");
    let (rot, rms, path) = accuracy(&poses(seg), &problem.poses).unwrap();
    eprintln!("median rotation error {rot:.4} deg, ATE {rms:.5} on path {path:.3}");
    assert!(rot < 0.5, "rotation error {rot}");
    assert!(rms < 0.01 * path, "ATE {rms} vs path {path}");
    assert!(seg.mean_reprojection_error() < 1.5);
    assert!(seg.mean_track_length() > 3.0);
}

#[test]
fn forward_tube_pinhole() {
    check(&TubeSpec {
        num_frames: 20,
        num_points: 3000,
        ..Default::default()
    });
}

#[test]
fn forward_tube_fisheye() {
    check(&TubeSpec {
        fisheye: true,
        num_frames: 16,
        num_points: 3000,
        seed: 5,
        ..Default::default()
    });
}

#[test]
fn same_seed_same_result() {
    let spec = TubeSpec {
        num_frames: 12,
        num_points: 2000,
        ..Default::default()
    };
    let input = generate(&spec).to_input();
    let a = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    let b = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    assert_eq!(a.segments, b.segments);
}

#[test]
fn degenerate_inputs_end_cleanly() {
    let spec = TubeSpec {
        num_frames: 1,
        num_points: 2000,
        ..Default::default()
    };
    let input = generate(&spec).to_input();
    let out = IncrementalMapper::default().run(&input, &NoProgress);
    assert!(out.segments.is_empty());
    assert_eq!(out.empty_reason, Some(EmptyReason::TooFewImages));

    // Images but no verified pairs.
    let spec = TubeSpec {
        num_frames: 5,
        num_points: 2000,
        ..Default::default()
    };
    let mut p = generate(&spec);
    p.matches.clear();
    let out = IncrementalMapper::default().run(&p.to_input(), &NoProgress);
    assert_eq!(out.empty_reason, Some(EmptyReason::NoVerifiedPairs));
}

/// Writes the default tube problem as a COLMAP database to $ENDOSFM_TUBE_DB (for manual
/// comparisons with COLMAP: `cargo test -p endosfm-sfm --test mapper_tube -- --ignored`).
#[test]
#[ignore]
fn write_tube_database() {
    let Ok(path) = std::env::var("ENDOSFM_TUBE_DB") else {
        eprintln!("skipped: set ENDOSFM_TUBE_DB");
        return;
    };
    let _ = std::fs::remove_file(&path);
    generate(&TubeSpec::default())
        .write_database(std::path::Path::new(&path))
        .unwrap();
}

/// Timing breakdown on a larger tube (`cargo test --release -p endosfm-sfm --test mapper_tube --
/// --ignored profile --nocapture`); ENDOSFM_TUBE_FISHEYE=1 for the fisheye camera.
#[test]
#[ignore]
fn profile_tube() {
    let spec = TubeSpec {
        num_frames: 40,
        fisheye: std::env::var("ENDOSFM_TUBE_FISHEYE").is_ok_and(|v| v == "1"),
        seed: 3,
        ..Default::default()
    };
    check(&spec);
}

/// A 30-frame tube whose matches do not cross between frames 1-14 and 15-30.
fn broken_tube() -> endosfm_sfm::tube::TubeProblem {
    let spec = TubeSpec {
        num_frames: 30,
        num_points: 4000,
        seed: 9,
        ..Default::default()
    };
    let mut problem = generate(&spec);
    problem.matches.retain(|&(a, b), _| (a <= 14) == (b <= 14));
    problem
}

/// A video whose frames 1..=14 and 15..=30 share no verified match (e.g. a blurred stretch):
/// two segments, each complete and accurate. With a minimum model size above 16, only none
/// would remain, and the run says why.
#[test]
fn broken_sequence_gives_two_segments() {
    let problem = broken_tube();
    let input = problem.to_input();
    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    let sizes: Vec<usize> = out.segments.iter().map(|s| s.images.len()).collect();
    assert_eq!(sizes, vec![16, 14]);
    assert_eq!(out.summaries[1].first_image, "frame_000001.png");
    assert_eq!(out.summaries[1].last_image, "frame_000014.png");
    for seg in &out.segments {
        let (rot, ate, path) = accuracy(&poses(seg), &problem.poses).unwrap();
        assert!(
            rot < 0.5 && ate < 0.01 * path,
            "rot {rot} ate {ate} path {path}"
        );
    }
    let out = IncrementalMapper::new(MapperOptions {
        min_model_size: 17,
        init_max_trials: 3,
        ..Default::default()
    })
    .run(&input, &NoProgress);
    assert!(out.segments.is_empty());
    assert_eq!(out.empty_reason, Some(EmptyReason::AllSegmentsTooSmall));
    assert!(out.stats.num_dropped_segments >= 2);
}

/// The second stretch of a broken sequence has too few matches per pair for the strict initial
/// pair (100 points): the mapper relaxes its thresholds for that segment too, not only while no
/// segment exists, and models both stretches.
#[test]
fn a_later_segment_starts_under_relaxed_thresholds() {
    let mut problem = broken_tube();
    for (&(a, _), m) in problem.matches.iter_mut() {
        if a > 14 {
            m.truncate(80);
        }
    }
    let input = problem.to_input();
    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    let sizes: Vec<usize> = out.segments.iter().map(|s| s.images.len()).collect();
    assert_eq!(sizes, vec![16, 14], "{:?}", out.stats);
    assert_eq!(out.summaries[0].first_image, "frame_000015.png");
    assert!(out.stats.num_init_relaxations >= 1);
    for seg in &out.segments {
        let (rot, ate, path) = accuracy(&poses(seg), &problem.poses).unwrap();
        assert!(
            rot < 0.5 && ate < 0.01 * path,
            "rot {rot} ate {ate} path {path}"
        );
    }
}

/// A camera that only rotates (no baseline): every pair is degenerate, the run ends cleanly
/// with `NoInitialPair`.
#[test]
fn pure_rotation_gives_no_initial_pair() {
    use endosfm_geometry::{Camera, CameraModelId, Rigid3};
    use endosfm_sfm::input::MapperInput;
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let cam = Camera::new(
        CameraModelId::Pinhole,
        640,
        480,
        vec![400.0, 400.0, 320.0, 240.0],
    )
    .unwrap();
    let points: Vec<Vector3<f64>> = (0..1500)
        .map(|_| {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                1.0,
            )
            .normalize()
                * rng.random_range(2.0..6.0)
        })
        .collect();
    let mut input = MapperInput::new();
    input.add_camera(1, cam.clone(), true);
    let mut index: Vec<Vec<Option<u32>>> = Vec::new();
    for f in 0..6u32 {
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.0, 0.03 * f as f64, 0.0),
            Vector3::zeros(),
        );
        let mut kps = Vec::new();
        let mut idx = vec![None; points.len()];
        for (k, p) in points.iter().enumerate() {
            if let Some(uv) = cam.project(&pose.transform_point(p)) {
                if uv.x > 0.0 && uv.y > 0.0 && uv.x < 640.0 && uv.y < 480.0 {
                    idx[k] = Some(kps.len() as u32);
                    kps.push(uv);
                }
            }
        }
        input
            .add_image(f + 1, &format!("r{f}.png"), 1, kps)
            .unwrap();
        index.push(idx);
    }
    for a in 0..6 {
        for b in a + 1..6 {
            let m: Vec<(u32, u32)> = (0..points.len())
                .filter_map(|k| Some((index[a][k]?, index[b][k]?)))
                .collect();
            input.add_pair(a as u32 + 1, b as u32 + 1, &m).unwrap();
        }
    }
    let out = IncrementalMapper::new(MapperOptions {
        min_model_size: 3,
        ..Default::default()
    })
    .run(&input, &NoProgress);
    assert!(out.segments.is_empty());
    assert_eq!(out.empty_reason, Some(EmptyReason::NoInitialPair));
}

/// Regression: on this tube (its wrong matches give one keypoint two matches within a pair) the
/// mapper once let a keypoint observe two 3D points, and writing the model failed with "image 12
/// point 424 already observes 3D point 406". Every frame must register, accurately, and every
/// segment must convert to a consistent COLMAP reconstruction (one 3D point per keypoint).
#[test]
fn one_point_per_keypoint_with_duplicate_matches() {
    let spec = TubeSpec {
        num_frames: 12,
        num_points: 2500,
        seed: 4,
        ..Default::default()
    };
    let problem = generate(&spec);
    let input = problem.to_input();
    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    assert_eq!(out.segments.len(), 1, "{:?}", out.empty_reason);
    let seg = &out.segments[0];
    assert_eq!(seg.images.len(), spec.num_frames, "every frame registers");
    for (&pid, p) in &seg.points {
        let mut images: Vec<u32> = p.track.iter().map(|o| o.0).collect();
        images.sort_unstable();
        images.dedup();
        assert_eq!(
            images.len(),
            p.track.len(),
            "point {pid}: two observations in one image"
        );
        for &(img, k) in &p.track {
            assert_eq!(
                seg.images[&img].point3d_ids[k as usize],
                Some(pid),
                "image {img} keypoint {k} is in the track of point {pid} but observes another"
            );
        }
    }
    seg.to_reconstruction(&input)
        .expect("a consistent COLMAP reconstruction");
    let (rot, rms, path) = accuracy(&poses(seg), &problem.poses).unwrap();
    assert!(rot < 0.5, "rotation error {rot} deg");
    assert!(rms < 0.01 * path, "ATE {rms} vs path {path}");
}

/// An unknown scope: the camera is only COLMAP's guess (SIMPLE_RADIAL, f = 1.2 x the longest
/// side, here 768 px for a true 400 px), not marked calibrated, so the mapper must estimate the
/// focal length while it maps, and the model must still meet the accuracy targets.
#[test]
fn estimates_the_focal_length_of_an_uncalibrated_camera() {
    use endosfm_geometry::{Camera, CameraModelId};
    let spec = TubeSpec {
        num_frames: 20,
        num_points: 3000,
        seed: 3,
        ..Default::default()
    };
    let problem = generate(&spec);
    let truth = problem.camera.mean_focal_length();
    let guess = Camera::default_guess(CameraModelId::SimpleRadial, 640, 480);
    assert!(
        guess.mean_focal_length() > 1.9 * truth,
        "the guess starts far off"
    );
    let input = problem.to_input_with_camera(guess, false);
    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    assert_eq!(out.segments.len(), 1, "{:?}", out.empty_reason);
    let seg = &out.segments[0];
    assert_eq!(seg.images.len(), spec.num_frames, "every frame registers");
    let focal = seg.cameras[&1].mean_focal_length();
    eprintln!("focal {focal:.2} px (truth {truth}, guess 768)");
    assert!(
        (focal / truth - 1.0).abs() < 0.01,
        "focal {focal} vs {truth}"
    );
    let (rot, rms, path) = accuracy(&poses(seg), &problem.poses).unwrap();
    eprintln!("median rotation error {rot:.4} deg, ATE {rms:.5} on path {path:.3}");
    assert!(rot < 0.5, "rotation error {rot}");
    assert!(rms < 0.01 * path, "ATE {rms} vs path {path}");
}
