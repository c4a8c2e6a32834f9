//! `endosfm match --pairs keyframes` on a rendered video whose camera rests for 1 s and then
//! moves (crates/bench/scenes/static_then_moving.toml): keyframes follow the ground-truth
//! motion (none while the camera is at rest), the pairs written are the keyframe pairs (the
//! farther window pairs only where the chain check cuts them), and the same database and seed
//! give the same files.

mod common;

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use common::{endosfm, pipeline_tools, run_ok};
use endosfm_colmap::Database;

/// Ground-truth camera centres by image name, from the scene's images.txt.
fn centres(images_txt: &Path) -> HashMap<String, [f64; 3]> {
    let text = std::fs::read_to_string(images_txt).unwrap();
    let mut out = HashMap::new();
    let mut header = true;
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        // Two lines per image: the pose line, then the observations.
        if header {
            let f: Vec<&str> = line.split_whitespace().collect();
            let v: Vec<f64> = f[1..8].iter().map(|x| x.parse().unwrap()).collect();
            let q = endosfm_geometry::nalgebra::UnitQuaternion::from_quaternion(
                endosfm_geometry::nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]),
            );
            let t = endosfm_geometry::nalgebra::Vector3::new(v[4], v[5], v[6]);
            let c = -(q.inverse() * t);
            out.insert(f[9].to_string(), [c.x, c.y, c.z]);
        }
        header = !header;
    }
    out
}

struct Row {
    name: String,
    keyframe: bool,
    reference: String,
    reason: String,
}

fn read_csv(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("name,keyframe,reference,inliers,motion,reason")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.splitn(6, ',').collect();
            assert_eq!(f.len(), 6, "{l}");
            Row {
                name: f[0].into(),
                keyframe: f[1] == "1",
                reference: f[2].into(),
                reason: f[5].trim_matches('"').into(),
            }
        })
        .collect()
}

#[test]
fn keyframes_follow_the_camera_motion() {
    if !pipeline_tools() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    common::render_scene(
        "crates/bench/scenes/static_then_moving.toml",
        &scene,
        &["--scale", "0.5", "--no-mesh"],
    );
    let extracted = tmp.path().join("extracted.db");
    run_ok(
        endosfm()
            .args(["-q", "extract"])
            .arg(scene.join("video.mp4"))
            .arg("--database")
            .arg(&extracted)
            .args([
                "--camera",
                "PINHOLE",
                "--camera-params",
                "120,120,120,120",
                "--keep-all-frames",
            ]),
    );
    let run = |dir: &str| {
        let d = tmp.path().join(dir);
        std::fs::create_dir_all(&d).unwrap();
        let db = d.join("database.db");
        std::fs::copy(&extracted, &db).unwrap();
        run_ok(
            endosfm()
                .args(["-q", "--seed", "5", "match", "--pairs", "keyframes"])
                // The moving second travels about 0.04 of the image side; 0.01 makes keyframes
                // there while staying 30x above the static frames' noise (below 0.0005).
                .args(["--overlap", "3", "--keyframe-motion", "0.01", "--database"])
                .arg(&db),
        );
        d
    };
    let a = run("a");
    let rows = read_csv(&a.join("keyframes.csv"));
    assert_eq!(rows.len(), 60);
    let list = std::fs::read_to_string(a.join("keyframes.txt")).unwrap();
    let keys: Vec<&str> = list.lines().collect();
    let from_csv: Vec<&str> = rows
        .iter()
        .filter(|r| r.keyframe)
        .map(|r| r.name.as_str())
        .collect();
    assert_eq!(keys, from_csv);
    assert_eq!(keys[0], "frame_000000.png");

    // The ground truth: frames within 0.05 mm of frame 0's position are the static segment.
    let c = centres(&scene.join("sparse/0_text/images.txt"));
    let at_rest = |n: &str| {
        let (p, q) = (c[n], c["frame_000000.png"]);
        // The resting camera still drifts by about 1e-4 mm a frame (the look-ahead); moving,
        // it travels 0.27 mm a frame.
        (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt() < 0.05
    };
    let resting: Vec<&str> = rows
        .iter()
        .map(|r| r.name.as_str())
        .filter(|n| at_rest(*n))
        .collect();
    assert!(resting.len() >= 25, "{} frames at rest", resting.len());
    for r in &rows[1..] {
        if at_rest(r.name.as_str()) {
            assert!(
                !r.keyframe,
                "{} is at rest but a keyframe: {}",
                r.name, r.reason
            );
            assert_eq!(r.reference, "frame_000000.png", "{}", r.name);
        }
    }
    // While moving (about 8 mm in 30 frames), keyframes keep coming: between two consecutive
    // ones the camera travelled, and no gap is longer than 15 frames.
    let index = |n: &str| rows.iter().position(|r| r.name.as_str() == n).unwrap();
    assert!(keys.len() >= 3, "keyframes {keys:?}");
    for w in keys.windows(2) {
        let (p, q) = (c[w[0]], c[w[1]]);
        let d = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt();
        assert!(d > 0.1, "keyframes {} and {}: {d} mm apart", w[0], w[1]);
        if !at_rest(w[0]) {
            assert!(index(w[1]) - index(w[0]) <= 15, "{keys:?}");
        }
    }
    let last_rest = rows.iter().rposition(|r| at_rest(r.name.as_str())).unwrap();
    assert!(
        index(*keys.last().unwrap()) + 15 >= rows.len() && index(keys[1]) > last_rest,
        "{keys:?}"
    );

    // The pairs written: keyframes with the next 3 keyframes, every other frame with its
    // reference (the previous keyframe) and the next keyframe. Each of these is required but
    // the window pairs of offset 2 and 3, which the chain check may cut.
    let mut expected = BTreeSet::new();
    let mut required = BTreeSet::new();
    for (j, k) in keys.iter().enumerate() {
        for (d, l) in keys.iter().skip(j + 1).take(3).enumerate() {
            expected.insert((k.to_string(), l.to_string()));
            if d == 0 {
                required.insert((k.to_string(), l.to_string()));
            }
        }
    }
    for (i, r) in rows.iter().enumerate() {
        if r.keyframe {
            continue;
        }
        let prev = rows[..i].iter().rev().find(|r| r.keyframe).unwrap();
        assert_eq!(r.reference, prev.name, "{}", r.name);
        expected.insert((prev.name.clone(), r.name.clone()));
        required.insert((prev.name.clone(), r.name.clone()));
        if let Some(next) = rows[i..].iter().find(|r| r.keyframe) {
            expected.insert((r.name.clone(), next.name.clone()));
            required.insert((r.name.clone(), next.name.clone()));
        }
    }
    let db = Database::open_read_only(a.join("database.db")).unwrap();
    let names: HashMap<u32, String> = db
        .images()
        .unwrap()
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let ordered = |x: u32, y: u32| {
        let (p, q) = (names[&x].clone(), names[&y].clone());
        if p < q {
            (p, q)
        } else {
            (q, p)
        }
    };
    let geoms: BTreeSet<(String, String)> = db
        .all_two_view_geometries()
        .unwrap()
        .iter()
        .map(|((x, y), _)| ordered(*x, *y))
        .collect();
    assert!(
        required.is_subset(&geoms) && geoms.is_subset(&expected),
        "written {geoms:?}, expected {expected:?}"
    );
    let matched: BTreeSet<(String, String)> = db
        .all_matches()
        .unwrap()
        .iter()
        .map(|((x, y), _)| ordered(*x, *y))
        .collect();
    assert_eq!(matched, geoms);
    // Non-keyframes are tracked by verified pairs with their keyframe.
    let verified = db
        .all_two_view_geometries()
        .unwrap()
        .into_iter()
        .filter(|(_, g)| g.inlier_matches.len() >= 60)
        .map(|((x, y), _)| ordered(x, y))
        .collect::<BTreeSet<_>>();
    for r in rows.iter().filter(|r| !r.keyframe) {
        assert!(
            verified.contains(&(r.reference.clone(), r.name.clone())),
            "{} -> {}",
            r.reference,
            r.name
        );
    }
    drop(db);

    // Same database and seed: the same files, byte for byte.
    let b = run("b");
    for f in ["keyframes.txt", "keyframes.csv", "database.db"] {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{f} differs between two runs"
        );
    }

    // Bad values are usage errors, before any work.
    let out = endosfm()
        .args(["match", "--pairs", "keyframes", "--keyframe-motion", "0"])
        .arg("--database")
        .arg(a.join("database.db"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", common::stderr(&out));
    let out = endosfm()
        .args([
            "match",
            "--pairs",
            "keyframes",
            "--keyframe-min-chain-confirmed",
            "1.5",
        ])
        .arg("--database")
        .arg(a.join("database.db"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", common::stderr(&out));
    assert!(common::stderr(&out).contains("--keyframe-min-chain-confirmed 1.5"));
}
