//! Keypoint refinement on a database whose truth is exact: four frames of one textured surface,
//! each zoomed 8% further (forward motion), keypoints given the detector's zoom-dependent radial
//! bias plus noise, and a few wrong matches among the verified inliers. After `refine_keypoints`
//! every track must be consistent with one surface point (up to the track's gauge), and the wrong
//! matches must be gone from the two-view geometries.

use endosfm_colmap::{Database, DbCamera, Keypoints, TwoViewConfig, TwoViewGeometry};
use endosfm_controllers::refine::refine_keypoints;
use endosfm_geometry::{Camera, CameraModelId};
use endosfm_matching::RefineOptions;
use endosfm_progress::NoProgress;
use image::GrayImage;
use rand::{Rng, SeedableRng};

const SIZE: u32 = 192;
const CENTRE: f64 = 96.0;
const ZOOM: f64 = 1.08;
const FRAMES: usize = 4;

/// A smooth random texture (Gaussian blobs on a gray base), deterministic in the seed.
fn texture(seed: u64) -> impl Fn(f64, f64) -> f64 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let blobs: Vec<(f64, f64, f64, f64)> = (0..(SIZE * SIZE / 40))
        .map(|_| {
            (
                rng.random_range(-20.0..SIZE as f64 + 20.0),
                rng.random_range(-20.0..SIZE as f64 + 20.0),
                rng.random_range(1.5..4.0),
                rng.random_range(-60.0..60.0),
            )
        })
        .collect();
    move |x, y| {
        let mut v = 120.0;
        for &(bx, by, s, a) in &blobs {
            let d2 = (x - bx).powi(2) + (y - by).powi(2);
            if d2 < 16.0 * s * s {
                v += a * (-d2 / (2.0 * s * s)).exp();
            }
        }
        v.clamp(1.0, 240.0)
    }
}

fn zoom(k: usize) -> f64 {
    ZOOM.powi(k as i32)
}

/// Frame k: the texture zoomed by ZOOM^k about the centre, 3x3 supersampled, 3% brighter per frame.
fn render(tex: &impl Fn(f64, f64) -> f64, k: usize) -> GrayImage {
    let z = zoom(k);
    GrayImage::from_fn(SIZE, SIZE, |x, y| {
        let mut s = 0.0;
        for sy in 0..3 {
            for sx in 0..3 {
                let px = x as f64 + (sx as f64 + 0.5) / 3.0;
                let py = y as f64 + (sy as f64 + 0.5) / 3.0;
                s += tex(CENTRE + (px - CENTRE) / z, CENTRE + (py - CENTRE) / z);
            }
        }
        image::Luma([((1.0 + 0.03 * k as f64) * s / 9.0)
            .round()
            .clamp(0.0, 255.0) as u8])
    })
}

/// Where the surface point `p` (frame-0 pixels) is seen in frame k.
fn truth(p: [f64; 2], k: usize) -> [f64; 2] {
    let z = zoom(k);
    [CENTRE + z * (p[0] - CENTRE), CENTRE + z * (p[1] - CENTRE)]
}

#[test]
fn refinement_makes_biased_tracks_consistent_and_removes_wrong_matches() {
    let tex = texture(11);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // Surface points that stay well inside every frame.
    let points: Vec<[f64; 2]> = (0..400)
        .map(|_| [rng.random_range(40.0..152.0), rng.random_range(40.0..152.0)])
        .filter(|&p| (0..FRAMES).all(|k| truth(p, k).iter().all(|&v| (14.0..178.0).contains(&v))))
        .collect();
    let n = points.len();
    assert!(n > 150, "{n} points");
    // Detected keypoints: truth + a radial bias that changes with the frame's zoom (-0.3 px per
    // frame, like a detector that under-follows scale) + noise of 0.25 px.
    let detected: Vec<Vec<[f32; 2]>> = (0..FRAMES)
        .map(|k| {
            points
                .iter()
                .map(|&p| {
                    let t = truth(p, k);
                    let (dx, dy) = (t[0] - CENTRE, t[1] - CENTRE);
                    let r = dx.hypot(dy).max(1e-9);
                    let bias = -0.3 * (k as f64 - 1.5);
                    [
                        (t[0] + bias * dx / r + rng.random_range(-0.25..0.25)) as f32,
                        (t[1] + bias * dy / r + rng.random_range(-0.25..0.25)) as f32,
                    ]
                })
                .collect()
        })
        .collect();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("database.db");
    let mut db = Database::create(&path).unwrap();
    let camera = DbCamera {
        camera_id: 1,
        camera: Camera::new(
            CameraModelId::Pinhole,
            SIZE as u64,
            SIZE as u64,
            vec![150.0, 150.0, CENTRE, CENTRE],
        )
        .unwrap(),
        has_prior_focal_length: true,
    };
    // Wrong partners: points 20k and 20k + 1 swapped (one-to-one, as mutual nearest neighbours
    // are), where they lie more than 8 px apart.
    let far = |i: usize| {
        let (p, q) = (points[i], points[i + 1]);
        (p[0] - q[0]).hypot(p[1] - q[1]) > 8.0
    };
    let is_wrong = |i: usize| {
        let first = i - i % 20;
        i % 20 < 2 && first + 1 < n && far(first)
    };
    let wrong = |i: usize| if i % 20 == 0 { i + 1 } else { i - 1 };
    db.write(|w| {
        let cam = w.add_camera(&camera.camera, true)?;
        for (k, kps) in detected.iter().enumerate() {
            let id = w.add_image(&format!("frame_{k:06}.png"), cam)?;
            w.write_keypoints(id, &Keypoints::from_xy(kps))?;
        }
        for a in 0..FRAMES {
            for b in a + 1..FRAMES {
                // Verified "inliers" that are not.
                let inliers: Vec<[u32; 2]> = (0..n)
                    .map(|i| [i as u32, if is_wrong(i) { wrong(i) } else { i } as u32])
                    .collect();
                let g = TwoViewGeometry::new(TwoViewConfig::Calibrated, inliers);
                w.write_two_view_geometry(a as u32 + 1, b as u32 + 1, &g)?;
            }
        }
        Ok(())
    })
    .unwrap();

    let frames = (0..FRAMES).map(|k| Ok((format!("frame_{k:06}.png"), render(&tex, k))));
    let summary = refine_keypoints(
        &mut db,
        frames,
        None,
        &RefineOptions::default(),
        &NoProgress,
    )
    .unwrap();
    eprintln!("{summary:#?}");
    assert_eq!(summary.pairs, 6);
    assert_eq!(summary.pairs_aligned, 6);

    // Consistency per track, after removing the track's gauge (the refined positions may all
    // move with one surface point: x_k = truth_k + zoom^k g).
    let refined: Vec<Keypoints> = (1..=FRAMES as u32)
        .map(|id| db.keypoints(id).unwrap().unwrap())
        .collect();
    let track_rms = |kps: &dyn Fn(usize, usize) -> [f64; 2], i: usize| {
        let e: Vec<[f64; 2]> = (0..FRAMES)
            .map(|k| {
                let (x, t) = (kps(k, i), truth(points[i], k));
                [x[0] - t[0], x[1] - t[1]]
            })
            .collect();
        let z2: f64 = (0..FRAMES).map(|k| zoom(k).powi(2)).sum();
        let g = [0, 1].map(|c| (0..FRAMES).map(|k| zoom(k) * e[k][c]).sum::<f64>() / z2);
        let ss: f64 = (0..FRAMES)
            .map(|k| (e[k][0] - zoom(k) * g[0]).powi(2) + (e[k][1] - zoom(k) * g[1]).powi(2))
            .sum();
        (ss / FRAMES as f64).sqrt()
    };
    let before = |k: usize, i: usize| detected[k][i].map(|v| v as f64);
    let after = |k: usize, i: usize| refined[k].xy(i).map(|v| v as f64);
    let mean = |f: &dyn Fn(usize, usize) -> [f64; 2]| {
        (0..n).map(|i| track_rms(f, i)).sum::<f64>() / n as f64
    };
    let (rms_before, rms_after) = (mean(&before), mean(&after));
    let mut per_track: Vec<f64> = (0..n).map(|i| track_rms(&after, i)).collect();
    per_track.sort_by(f64::total_cmp);
    let median_after = per_track[n / 2];
    eprintln!(
        "track inconsistency: mean {rms_before:.3} px before, {rms_after:.3} px after (median {median_after:.3})"
    );
    assert!(
        rms_before > 0.3,
        "the test's bias is too small: {rms_before}"
    );
    assert!(
        median_after < 0.04,
        "median track inconsistency {median_after:.3} px"
    );
    assert!(
        rms_after < 0.08,
        "refined tracks are inconsistent by {rms_after:.3} px (before {rms_before:.3})"
    );

    // The wrong matches were not confirmed and are gone; nearly all true ones stay.
    let mut kept_true = 0;
    for a in 1..=FRAMES as u32 {
        for b in a + 1..=FRAMES as u32 {
            let g = db.two_view_geometry(a, b).unwrap().unwrap();
            for &[i, j] in &g.inlier_matches {
                assert_eq!(i, j, "pair ({a}, {b}) kept the wrong match ({i}, {j})");
                kept_true += 1;
            }
        }
    }
    // Some are lost to flat or saturated patches; most must stay.
    let true_matches = 6 * (0..n).filter(|&i| !is_wrong(i)).count();
    assert!(
        kept_true as f64 > 0.8 * true_matches as f64,
        "only {kept_true} of {true_matches} true matches kept"
    );
}
