//! `endosfm match` and `endosfm eval matches` end to end on a synthetic database with exact
//! geometry: pairs verified as CALIBRATED with the true relative pose, readable by pycolmap
//! (when the Python oracle is present), metrics consistent with the ground truth.

use std::path::{Path, PathBuf};
use std::process::Command;

use endosfm_colmap::Image;
use endosfm_colmap::{
    Database, DescriptorType, Descriptors, Keypoints, Reconstruction, TwoViewConfig,
};
use endosfm_geometry::nalgebra::{UnitQuaternion, Vector2, Vector3};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};

fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("ENDOSFM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(".endosfm/venv/bin/python");
    p.exists().then_some(p)
}

fn require_oracles() -> bool {
    std::env::var("ENDOSFM_REQUIRE_ORACLES").is_ok_and(|v| v == "1")
}

/// Deterministic uniform numbers in [-1, 1) (the test needs no RNG crate).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

const N_IMAGES: usize = 5;
const DIM: usize = 64;

fn pose(k: usize) -> Rigid3 {
    let r = UnitQuaternion::from_euler_angles(0.01 * k as f64, 0.04 * k as f64, 0.0);
    let c = Vector3::new(0.35 * k as f64, 0.05 * k as f64, 0.1 * k as f64);
    Rigid3::new(r, -(r * c))
}

/// Writes the database and a ground-truth model; returns the camera.
fn build(db_path: &Path, gt_dir: &Path) -> Camera {
    let cam = Camera::new(
        CameraModelId::Pinhole,
        640,
        480,
        vec![500.0, 500.0, 320.0, 240.0],
    )
    .unwrap();
    let mut rng = Lcg(7);
    let points: Vec<Vector3<f64>> = (0..500)
        .map(|_| Vector3::new(4.0 * rng.next(), 3.0 * rng.next(), 7.0 + 3.0 * rng.next()))
        .collect();
    let desc: Vec<Vec<f32>> = (0..points.len())
        .map(|_| (0..DIM).map(|_| rng.next() as f32).collect())
        .collect();
    let mut db = Database::create(db_path).unwrap();
    let mut model = Reconstruction::new();
    model.add_camera(1, cam.clone());
    db.write(|w| {
        let cam_id = w.add_camera(&cam, true)?;
        assert_eq!(cam_id, 1);
        for k in 0..N_IMAGES {
            let name = format!("frame_{k:04}.png");
            let id = w.add_image(&name, cam_id)?;
            let (mut xy, mut d) = (Vec::new(), Vec::new());
            for (p, pd) in points.iter().zip(&desc) {
                let Some(uv) = cam.project(&pose(k).transform_point(p)) else {
                    continue;
                };
                if uv.x < 0.0 || uv.y < 0.0 || uv.x >= 640.0 || uv.y >= 480.0 {
                    continue;
                }
                xy.push([uv.x as f32, uv.y as f32]);
                d.extend(pd.iter().map(|v| v + 0.05 * rng.next() as f32));
            }
            // Distractors: random positions, random descriptors.
            for _ in 0..150 {
                xy.push([
                    (320.0 + 319.0 * rng.next()) as f32,
                    (240.0 + 239.0 * rng.next()) as f32,
                ]);
                d.extend((0..DIM).map(|_| rng.next() as f32));
            }
            w.write_keypoints(id, &Keypoints::from_xy(&xy))?;
            w.write_descriptors(
                id,
                &Descriptors::from_f32(DescriptorType::Undefined, DIM, &d)?,
            )?;
            let mut im = Image::new(id, 1, name, Vec::new());
            im.cam_from_world = Some(pose(k));
            model.add_image(im).unwrap();
        }
        Ok(())
    })
    .unwrap();
    std::fs::create_dir_all(gt_dir).unwrap();
    model.write_text(gt_dir).unwrap();
    cam
}

fn endosfm(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(args)
        .output()
        .expect("run endosfm")
}

#[test]
fn match_verify_and_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("database.db");
    let gt = dir.path().join("gt");
    build(&db_path, &gt);
    let db_s = db_path.to_str().unwrap();
    let out = endosfm(&[
        "match",
        "--database",
        db_s,
        "--overlap",
        "2",
        "--guided",
        "--seed",
        "3",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let db = Database::open_read_only(&db_path).unwrap();
    let geoms = db.all_two_view_geometries().unwrap();
    // Sequential with overlap 2 on 5 frames: 4 + 3 pairs.
    assert_eq!(geoms.len(), 7);
    let ids: std::collections::HashMap<u32, usize> = db
        .images()
        .unwrap()
        .into_iter()
        .map(|i| (i.image_id, i.name[6..10].parse().unwrap()))
        .collect();
    for ((a, b), g) in &geoms {
        assert_eq!(g.config, TwoViewConfig::Calibrated, "pair {a} {b}");
        let truth = pose(ids[b]).compose(&pose(ids[a]).inverse());
        let est = g.cam2_from_cam1.as_ref().unwrap();
        let err = est.rotation.angle_to(&truth.rotation);
        assert!(err < 2e-3, "pair ({a}, {b}): rotation error {err}");
        assert!(est.translation.dot(&truth.translation.normalize()) > 0.99);
        assert!(g.inlier_matches.len() > 150, "{}", g.inlier_matches.len());
        // Every inlier is a true correspondence: its keypoints reproject within 3 px of the
        // epipolar line of the true pose (distractors are random).
        let (ka, kb) = (
            db.keypoints(*a).unwrap().unwrap(),
            db.keypoints(*b).unwrap().unwrap(),
        );
        let e = endosfm_estimators::RelativePose {
            rotation: truth.rotation,
            translation: truth.translation.normalize(),
        }
        .essential();
        let bad = g
            .inlier_matches
            .iter()
            .filter(|m| {
                let [x1, y1] = ka.xy(m[0] as usize);
                let [x2, y2] = kb.xy(m[1] as usize);
                let r1 = Vector3::new(
                    (x1 as f64 - 320.0) / 500.0,
                    (y1 as f64 - 240.0) / 500.0,
                    1.0,
                )
                .normalize();
                let r2 = Vector3::new(
                    (x2 as f64 - 320.0) / 500.0,
                    (y2 as f64 - 240.0) / 500.0,
                    1.0,
                )
                .normalize();
                endosfm_estimators::angular_epipolar_error_sq(&e, &r1, &r2).sqrt() * 500.0 > 3.0
            })
            .count();
        assert!(
            bad <= 3,
            "pair ({a}, {b}): {bad} inliers off the true epipolar geometry"
        );
    }

    // Metrics against the ground truth.
    let out = endosfm(&[
        "eval",
        "matches",
        db_s,
        "--reference",
        gt.to_str().unwrap(),
        "--format",
        "json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = &j["all"];
    assert_eq!(all["num_pairs"], 7);
    let inl = all["inliers_per_pair"].as_f64().unwrap();
    let pgt = all["pgt_inliers_per_pair"].as_f64().unwrap();
    assert!(pgt <= inl && pgt > 0.98 * inl, "pGT {pgt} vs inliers {inl}");
    let p50 = all["rotation_error_deg"][4].as_f64().unwrap();
    assert!(p50 < 0.1, "{p50}");
    assert_eq!(all["rotation_under_30_pct"].as_f64().unwrap(), 100.0);
    let csv = endosfm(&["eval", "matches", db_s, "--format", "csv"]);
    assert!(String::from_utf8_lossy(&csv.stdout).starts_with("metric,all\nimages,5\n"));

    // Same seed, same database contents.
    let copy = dir.path().join("copy.db");
    build(&copy, &dir.path().join("gt2"));
    let out = endosfm(&[
        "match",
        "--database",
        copy.to_str().unwrap(),
        "--overlap",
        "2",
        "--guided",
        "--seed",
        "3",
    ]);
    assert!(out.status.success());
    let g2 = Database::open_read_only(&copy)
        .unwrap()
        .all_two_view_geometries()
        .unwrap();
    assert_eq!(geoms, g2);

    // pycolmap reads what we wrote.
    let Some(py) = python() else {
        assert!(
            !require_oracles(),
            "ENDOSFM_REQUIRE_ORACLES=1 but no Python oracle"
        );
        eprintln!("skipped: pycolmap oracle (no Python venv)");
        return;
    };
    let script = r#"
import sys, json, pycolmap
db = pycolmap.Database.open(sys.argv[1]) if hasattr(pycolmap.Database, "open") else pycolmap.Database(sys.argv[1])
g = db.read_two_view_geometry(1, 2)
q = g.cam2_from_cam1.rotation.quat
print(json.dumps({"config": int(g.config), "n": int(g.inlier_matches.shape[0]), "q": [float(v) for v in q]}))
"#;
    let out = Command::new(py)
        .args(["-c", script, db_s])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ours = geoms.iter().find(|(k, _)| *k == (1, 2)).unwrap();
    assert_eq!(j["config"], 2);
    assert_eq!(
        j["n"].as_u64().unwrap() as usize,
        ours.1.inlier_matches.len()
    );
    // pycolmap's quat is (x, y, z, w).
    let q = ours.1.cam2_from_cam1.as_ref().unwrap().qvec_wxyz();
    let p: Vec<f64> = j["q"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let same =
        (p[3] - q[0]).abs() + (p[0] - q[1]).abs() + (p[1] - q[2]).abs() + (p[2] - q[3]).abs();
    let flipped =
        (p[3] + q[0]).abs() + (p[0] + q[1]).abs() + (p[1] + q[2]).abs() + (p[2] + q[3]).abs();
    assert!(same.min(flipped) < 1e-9, "pycolmap {p:?} vs ours {q:?}");
    let _ = Vector2::<f64>::zeros();
}

#[test]
fn bad_arguments_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("database.db");
    build(&db_path, &dir.path().join("gt"));
    let db_s = db_path.to_str().unwrap();
    let out = endosfm(&["match", "--database", db_s, "--pairs", "nonsense"]);
    assert_eq!(out.status.code(), Some(2));
    let list = dir.path().join("pairs.txt");
    std::fs::write(
        &list,
        "frame_0000.png frame_0003.png\nframe_0000.png missing.png\n",
    )
    .unwrap();
    let out = endosfm(&[
        "match",
        "--database",
        db_s,
        "--pairs",
        list.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("pairs.txt:2: unknown image \"missing.png\""),
        "{err}"
    );
    let out = endosfm(&["eval", "matches", db_s, "--format", "xml"]);
    assert_eq!(out.status.code(), Some(2));
    let out = endosfm(&["match", "--database", db_s, "--sampler", "prosac"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected uniform or progressive"));
}

#[test]
fn progressive_sampling_verifies_as_well_and_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let mut geometries = Vec::new();
    for run in 0..2 {
        let db_path = dir.path().join(format!("database{run}.db"));
        let gt = dir.path().join(format!("gt{run}"));
        build(&db_path, &gt);
        let db_s = db_path.to_str().unwrap();
        if run == 1 {
            // Matched uniformly first: the progressive run replaces those results.
            let out = endosfm(&["match", "--database", db_s, "--overlap", "2"]);
            assert!(out.status.success());
        }
        let args = [
            "match",
            "--database",
            db_s,
            "--overlap",
            "2",
            "--sampler",
            "progressive",
        ];
        let out = endosfm(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let out = endosfm(&[
            "eval",
            "matches",
            db_s,
            "--reference",
            gt.to_str().unwrap(),
            "--format",
            "json",
        ]);
        assert!(out.status.success());
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let all = &j["all"];
        assert_eq!(all["num_pairs"], 7);
        assert!(all["rotation_error_deg"][4].as_f64().unwrap() < 0.1);
        geometries.push(
            Database::open_read_only(&db_path)
                .unwrap()
                .all_two_view_geometries()
                .unwrap(),
        );
    }
    // The same seed gives the same geometries, whether the database was matched before or not.
    assert_eq!(geometries[0], geometries[1]);
}

#[test]
fn pair_listings() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("database.db");
    build(&db_path, &dir.path().join("gt"));
    let db_s = db_path.to_str().unwrap();
    let lines = |args: &[&str]| -> Vec<String> {
        let out = endosfm(args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(String::from)
            .collect()
    };
    let ex = lines(&[
        "match",
        "--database",
        db_s,
        "--pairs",
        "exhaustive",
        "--list-pairs",
    ]);
    assert_eq!(ex.len(), 10);
    let seq = lines(&[
        "match",
        "--database",
        db_s,
        "--overlap",
        "1",
        "--list-pairs",
    ]);
    assert_eq!(
        seq,
        (0..4)
            .map(|k| format!("frame_{k:04}.png frame_{:04}.png", k + 1))
            .collect::<Vec<_>>()
    );
    // Retrieval adds the top-1 frame beyond the window of 1 for each frame: the sequential pairs
    // plus pairs at distance >= 2, all distinct and valid.
    let ret = lines(&[
        "match",
        "--database",
        db_s,
        "--pairs",
        "retrieval",
        "--overlap",
        "1",
        "--retrieval-top-k",
        "1",
        "--vocabulary-size",
        "8",
        "--list-pairs",
    ]);
    assert!(ret.len() > seq.len() && ret.len() <= 10, "{ret:?}");
    assert!(seq.iter().all(|p| ret.contains(p)));
    let list = dir.path().join("pairs.txt");
    std::fs::write(&list, "# loop\nframe_0004.png frame_0000.png\n").unwrap();
    let f = lines(&[
        "match",
        "--database",
        db_s,
        "--pairs",
        list.to_str().unwrap(),
        "--list-pairs",
    ]);
    assert_eq!(f, vec!["frame_0004.png frame_0000.png".to_string()]);
}
