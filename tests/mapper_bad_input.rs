//! `endosfm map` on databases that cannot give a model (issue 9, "Bad input"): no verified pairs,
//! every pair degenerate (pure rotation: all camera centres identical), a single frame, no images,
//! pairs below the match minimum, a file that is not a database. Each run must end within a time
//! limit, exit 1 with a message that says why, and leave summary.json with the reason and no models.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use endosfm_colmap::{Database, Keypoints, TwoViewConfig, TwoViewGeometry};
use endosfm_geometry::nalgebra::{UnitQuaternion, Vector2, Vector3};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use endosfm_sfm::tube::{generate, TubeSpec};

/// Far above a normal run on these tiny databases (well under a second): only a hang reaches it.
const LIMIT: Duration = Duration::from_secs(120);

fn run_map(db: &Path, out: &Path) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(["map", "--database"])
        .arg(db)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if t.elapsed() > LIMIT {
            let _ = child.kill();
            panic!(
                "endosfm map on {} did not end within {LIMIT:?}",
                db.display()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Runs the mapper and checks the clean failure: exit code 1, `message` on stderr and stdout, no
/// panic, summary.json with `message` as empty_reason, no registered image and no model folder.
fn expect_no_model(db: &Path, out: &Path, message: &str) -> serde_json::Value {
    let o = run_map(db, out);
    let stderr = String::from_utf8_lossy(&o.stderr);
    let stdout = String::from_utf8_lossy(&o.stdout);
    eprintln!("stdout:\n{stdout}\nstderr:\n{stderr}");
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains(&format!("no model: {message}")), "{stderr}");
    assert!(stdout.contains(&format!("No model: {message}")), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["empty_reason"], message);
    assert_eq!(summary["num_registered_images"], 0);
    assert_eq!(summary["segments"].as_array().map(Vec::len), Some(0));
    assert!(!out.join("sparse/0").exists());
    summary
}

/// A seeded uniform generator (SplitMix64), enough for test geometry.
struct SplitMix(u64);

impl SplitMix {
    fn random_range(&mut self, r: std::ops::Range<f64>) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        r.start + (r.end - r.start) * (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

const NO_PAIRS: &str = "the database has no verified image pairs (no two images share enough geometrically verified matches, or 'endosfm match' has not run)";
const NO_INIT: &str = "no image pair gives a usable initialisation (too few inliers, or every pair is degenerate: pure rotation or a plane)";
const TOO_FEW: &str = "fewer than two images in the database";

/// A camera turning in place (pan and tilt, no translation) in front of points 2 to 6 units
/// away: every pair is related by a pure rotation, so no pair can be triangulated. The matches
/// are exact correspondences (noise 0.5 px) and labelled CALIBRATED, as a matcher that did not
/// detect the rotation would write them: the mapper itself must find the degeneracy.
fn write_pure_rotation_database(path: &Path, num_frames: usize) {
    let mut rng = SplitMix(7);
    let camera = Camera::new(
        CameraModelId::Pinhole,
        640,
        480,
        vec![400.0, 400.0, 320.0, 240.0],
    )
    .unwrap();
    let points: Vec<Vector3<f64>> = (0..3000)
        .map(|_| {
            let d = Vector3::new(
                rng.random_range(-1.2..1.2),
                rng.random_range(-0.9..0.9),
                1.0,
            )
            .normalize();
            d * rng.random_range(2.0..6.0)
        })
        .collect();
    let poses: Vec<Rigid3> = (0..num_frames)
        .map(|k| {
            let q = UnitQuaternion::from_euler_angles(0.01 * k as f64, 0.04 * k as f64, 0.0);
            Rigid3::new(q, Vector3::zeros())
        })
        .collect();
    // Per frame: keypoints, and per point its keypoint index.
    let mut keypoints: Vec<Vec<[f32; 2]>> = Vec::new();
    let mut index: Vec<Vec<Option<u32>>> = Vec::new();
    for pose in &poses {
        let mut kps = Vec::new();
        let mut idx = vec![None; points.len()];
        for (k, p) in points.iter().enumerate() {
            let pc = pose.transform_point(p);
            let Some(uv) = camera.project(&pc).filter(|_| pc.z > 0.1) else {
                continue;
            };
            let uv = uv + Vector2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
            if uv.x < 1.0 || uv.y < 1.0 || uv.x > 639.0 || uv.y > 479.0 {
                continue;
            }
            idx[k] = Some(kps.len() as u32);
            kps.push([uv.x as f32, uv.y as f32]);
        }
        keypoints.push(kps);
        index.push(idx);
    }
    let mut db = Database::create(path).unwrap();
    db.write(|w| {
        let cam = w.add_camera(&camera, true)?;
        for (f, kps) in keypoints.iter().enumerate() {
            let id = f as u32 + 1;
            w.add_image_with_id(id, &format!("frame_{id:06}.png"), cam)?;
            w.write_keypoints(id, &Keypoints::from_xy(kps))?;
        }
        w.write_trivial_rigs_and_frames()?;
        for a in 0..num_frames {
            for b in a + 1..num_frames.min(a + 5) {
                let mm: Vec<[u32; 2]> = index[a]
                    .iter()
                    .zip(&index[b])
                    .filter_map(|(x, y)| Some([(*x)?, (*y)?]))
                    .collect();
                assert!(mm.len() > 500, "frames {a}, {b} share {} points", mm.len());
                w.write_matches(a as u32 + 1, b as u32 + 1, &mm)?;
                let g = TwoViewGeometry::new(TwoViewConfig::Calibrated, mm);
                w.write_two_view_geometry(a as u32 + 1, b as u32 + 1, &g)?;
            }
        }
        Ok(())
    })
    .unwrap();
}

#[test]
fn pure_rotation_ends_with_no_initial_pair() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("database.db");
    write_pure_rotation_database(&db, 12);
    let summary = expect_no_model(&db, &dir.path().join("out"), NO_INIT);
    assert_eq!(summary["num_images"], 12);
    assert!(summary["num_verified_pairs"].as_u64().unwrap() > 20);
}

#[test]
fn no_verified_pairs_reports_why() {
    let dir = tempfile::tempdir().unwrap();
    let mut problem = generate(&TubeSpec {
        num_frames: 6,
        num_points: 1000,
        ..Default::default()
    });
    problem.matches.clear();
    let db = dir.path().join("database.db");
    problem.write_database(&db).unwrap();
    let summary = expect_no_model(&db, &dir.path().join("out"), NO_PAIRS);
    assert_eq!(summary["num_images"], 6);
    assert_eq!(summary["num_verified_pairs"], 0);
}

#[test]
fn pairs_below_the_match_minimum_count_as_no_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let mut problem = generate(&TubeSpec {
        num_frames: 6,
        num_points: 1000,
        outlier_ratio: 0.0,
        ..Default::default()
    });
    // 10 matches per pair: below the mapper's minimum of 15.
    for m in problem.matches.values_mut() {
        m.truncate(10);
    }
    let db = dir.path().join("database.db");
    problem.write_database(&db).unwrap();
    expect_no_model(&db, &dir.path().join("out"), NO_PAIRS);
}

#[test]
fn single_frame_and_empty_database() {
    let dir = tempfile::tempdir().unwrap();
    let problem = generate(&TubeSpec {
        num_frames: 1,
        num_points: 1000,
        ..Default::default()
    });
    let db = dir.path().join("one.db");
    problem.write_database(&db).unwrap();
    let summary = expect_no_model(&db, &dir.path().join("out1"), TOO_FEW);
    assert_eq!(summary["num_images"], 1);

    let db = dir.path().join("empty.db");
    Database::create(&db).unwrap();
    let summary = expect_no_model(&db, &dir.path().join("out0"), TOO_FEW);
    assert_eq!(summary["num_images"], 0);
}

#[test]
fn not_a_database_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let db: PathBuf = dir.path().join("garbage.db");
    std::fs::write(
        &db,
        b"this is not an SQLite file, just some bytes\n".repeat(200),
    )
    .unwrap();
    let o = run_map(&db, &dir.path().join("out"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    eprintln!("{stderr}");
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("garbage.db"), "{stderr}");
}
