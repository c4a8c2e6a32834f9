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

/// The two-plane scene: the camera (focal length `F`, at the origin in frame 0, looking along
/// +z) moves by `k * STEP` in frame k, over a wall at depth 1 left of x = 0 and at depth 2 right of
/// it, so that the pairs have parallax (one plane, or forward motion alone, would leave the
/// epipolar geometry ambiguous). A wall point is named by where frame 0 sees it.
const F: f64 = 150.0;
const STEP: [f64; 2] = [0.03, 0.05];

/// The depth of the wall seen at frame-0 pixel column `x`.
fn depth(x: f64) -> f64 {
    if x < CENTRE {
        1.0
    } else {
        2.0
    }
}

/// Where frame k sees the wall point that frame 0 sees at `p`.
fn two_plane_truth(p: [f64; 2], k: usize) -> [f64; 2] {
    let z = depth(p[0]);
    let (x, y) = ((p[0] - CENTRE) * z / F, (p[1] - CENTRE) * z / F);
    let (tx, tz) = (k as f64 * STEP[0], k as f64 * STEP[1]);
    [CENTRE + F * (x - tx) / (z - tz), CENTRE + F * y / (z - tz)]
}

/// The frame-0 pixel of the wall point that frame k sees at `q` (the inverse of
/// [`two_plane_truth`] on the plane that is in view there).
fn two_plane_source(q: [f64; 2], k: usize) -> [f64; 2] {
    let (tx, tz) = (k as f64 * STEP[0], k as f64 * STEP[1]);
    let on = |z: f64| {
        let x = (q[0] - CENTRE) * (z - tz) / F + tx;
        let y = (q[1] - CENTRE) * (z - tz) / F;
        [CENTRE + F * x / z, CENTRE + F * y / z]
    };
    let near = on(1.0);
    if near[0] < CENTRE {
        return near;
    }
    let far = on(2.0);
    if far[0] >= CENTRE {
        far
    } else {
        near
    }
}

/// Frame k of the two-plane scene, 3x3 supersampled.
fn render_two_planes(tex: &impl Fn(f64, f64) -> f64, k: usize) -> GrayImage {
    GrayImage::from_fn(SIZE, SIZE, |x, y| {
        let mut s = 0.0;
        for sy in 0..3 {
            for sx in 0..3 {
                let q = [
                    x as f64 + (sx as f64 + 0.5) / 3.0,
                    y as f64 + (sy as f64 + 0.5) / 3.0,
                ];
                let p = two_plane_source(q, k);
                s += tex(p[0], p[1]);
            }
        }
        image::Luma([(s / 9.0).round().clamp(0.0, 255.0) as u8])
    })
}

/// The pair of the two-plane test whose "inliers" are all wrong: frame 3's keypoints are where
/// a camera of another focal length and motion would see the points, a match set that a
/// fundamental matrix explains and an essential matrix of the true camera does not (like the
/// repeated folds a pair 20° apart can match).
const GARBAGE: (usize, usize) = (0, 3);

/// Where that other camera sees the wall point that frame 0 sees at `p`.
fn wrong_view(p: [f64; 2]) -> [f32; 2] {
    let z = depth(p[0]);
    let (x, y) = ((p[0] - CENTRE) * z / F, (p[1] - CENTRE) * z / F);
    let (f, tx, tz) = (1.4 * F, -0.04, 0.1);
    [
        (CENTRE + f * (x - tx) / (z - tz)) as f32,
        (CENTRE + f * y / (z - tz)) as f32,
    ]
}

/// A pair kept whole (here every pair: each image is "weakly confirmed" under an unreachable
/// support bound) keeps the inliers of a new verification at 1 px, not its near misses: matches to
/// a second keypoint 4 px across the epipolar line, which the match stage's 3 px admit. A pair of
/// wrong matches fails that verification and keeps its confirmed matches alone.
#[test]
fn pairs_kept_whole_lose_their_near_misses_to_a_tight_verification() {
    let tex = texture(11);
    let truth = two_plane_truth;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let points: Vec<[f64; 2]> = (0..300)
        .map(|_| [rng.random_range(40.0..152.0), rng.random_range(40.0..152.0)])
        .filter(|&p| (0..FRAMES).all(|k| truth(p, k).iter().all(|&v| (14.0..178.0).contains(&v))))
        .filter(|&p| (p[0] - CENTRE).abs() > 10.0)
        .collect();
    // Every pair's epipole: the camera moves along STEP in each frame.
    let epipole = [CENTRE + F * STEP[0] / STEP[1], CENTRE];
    let n = points.len();
    // Keypoints 0..n: truth plus 0.2 px of noise; n..2n: the same points moved 4 px across their
    // epipolar line (through the epipole): about 2 px for the verification's error, which shares
    // a pair's distance between its two rays; 2n..3n: the wrong view of GARBAGE.
    let keypoints: Vec<Vec<[f32; 2]>> = (0..FRAMES)
        .map(|k| {
            let exact: Vec<[f64; 2]> = points.iter().map(|&p| truth(p, k)).collect();
            let noisy = exact.iter().map(|t| {
                [
                    (t[0] + rng.random_range(-0.2..0.2)) as f32,
                    (t[1] + rng.random_range(-0.2..0.2)) as f32,
                ]
            });
            let noisy: Vec<[f32; 2]> = noisy.collect();
            let across = exact.iter().map(|t| {
                let (dx, dy) = (t[0] - epipole[0], t[1] - epipole[1]);
                let r = dx.hypot(dy);
                [(t[0] - 4.0 * dy / r) as f32, (t[1] + 4.0 * dx / r) as f32]
            });
            noisy
                .into_iter()
                .chain(across)
                .chain(points.iter().map(|&p| wrong_view(p)))
                .collect()
        })
        .collect();
    let near_miss = |i: usize| i % 5 == 2;
    let run = |whole_pair_max_error_px: f64| {
        let dir = tempfile::tempdir().unwrap();
        let mut db = Database::create(&dir.path().join("database.db")).unwrap();
        let camera = Camera::new(
            CameraModelId::Pinhole,
            SIZE as u64,
            SIZE as u64,
            vec![F, F, CENTRE, CENTRE],
        )
        .unwrap();
        db.write(|w| {
            let cam = w.add_camera(&camera, true)?;
            for (k, kps) in keypoints.iter().enumerate() {
                let id = w.add_image(&format!("frame_{k:06}.png"), cam)?;
                w.write_keypoints(id, &Keypoints::from_xy(kps))?;
            }
            for a in 0..FRAMES {
                for b in a + 1..FRAMES {
                    let partner = |i: usize| match (a, b) {
                        GARBAGE => 2 * n + i,
                        _ if near_miss(i) => n + i,
                        _ => i,
                    };
                    let inliers: Vec<[u32; 2]> =
                        (0..n).map(|i| [i as u32, partner(i) as u32]).collect();
                    let g = TwoViewGeometry::new(TwoViewConfig::Calibrated, inliers);
                    w.write_two_view_geometry(a as u32 + 1, b as u32 + 1, &g)?;
                }
            }
            Ok(())
        })
        .unwrap();
        let opts = RefineOptions {
            min_image_confirmed: usize::MAX,
            whole_pair_max_error_px,
            ..Default::default()
        };
        let frames = (0..FRAMES).map(|k| {
            let name = format!("frame_{k:06}.png");
            Ok((name, render_two_planes(&tex, k)))
        });
        let summary = refine_keypoints(&mut db, frames, None, &opts, &NoProgress).unwrap();
        let mut near = 0;
        let mut right = 0;
        let garbage = db
            .two_view_geometry(GARBAGE.0 as u32 + 1, GARBAGE.1 as u32 + 1)
            .unwrap()
            .unwrap()
            .inlier_matches
            .len();
        for a in 1..=FRAMES as u32 {
            for b in a + 1..=FRAMES as u32 {
                if (a as usize - 1, b as usize - 1) == GARBAGE {
                    continue;
                }
                let g = db.two_view_geometry(a, b).unwrap().unwrap();
                for &[i, j] in &g.inlier_matches {
                    if j as usize >= n {
                        near += 1;
                    } else {
                        assert_eq!(i, j, "a match the test did not write");
                        right += 1;
                    }
                }
            }
        }
        (summary, near, right, garbage)
    };
    let pairs = FRAMES * (FRAMES - 1) / 2 - 1;
    let true_matches = pairs * (0..n).filter(|&i| !near_miss(i)).count();
    let near_misses = pairs * (0..n).filter(|&i| near_miss(i)).count();
    // As verified: every pair whole, near misses and all.
    let (summary, near, right, garbage) = run(0.0);
    assert_eq!(summary.pairs_reverified, 0);
    assert_eq!((near, right, garbage), (near_misses, true_matches, n));
    // Verified again at 1 px: the near misses go, the true matches stay, and the pair of wrong
    // matches (explained by F alone) keeps what patch alignment confirmed of it (next to nothing).
    let (summary, near, right, garbage) = run(1.0);
    eprintln!("{summary:#?}");
    assert_eq!(summary.pairs_reverified, pairs);
    assert_eq!(summary.pairs_whole_unverified, 1);
    assert!(garbage * 20 < n, "{garbage} of {n} wrong matches kept");
    assert!(
        near * 20 < near_misses,
        "{near} of {near_misses} near misses kept"
    );
    assert!(
        right as f64 > 0.95 * true_matches as f64,
        "{right} of {true_matches} true matches kept"
    );
}
