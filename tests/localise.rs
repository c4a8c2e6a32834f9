//! `endosfm map --image-list` and `endosfm localise` end to end: a rendered colonoscopy video is
//! extracted and matched, every other frame is mapped, the others are localised against the
//! model; poses are checked against the scene's ground truth (after the Sim3 alignment the eval
//! crate uses), the model against pycolmap, frames.csv for a status per frame. Bad input (an
//! unknown name in the list, a database the models do not belong to) fails clearly and leaves
//! the models as they were.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use endosfm_colmap::{Database, Reconstruction};
use endosfm_eval::shared_pose_pairs;
use endosfm_eval::trajectory_errors;
use endosfm_eval::AlignOptions;

mod common;
use common::{endosfm, pipeline_tools, require, root, run_ok, stderr};

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or(root().join(".endosfm/venv/bin/python"));
    p.is_file().then_some(p)
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    (header, rows)
}

/// Renders, extracts and matches a short video; returns (scene dir, database).
fn prepared_scene(tmp: &Path, frames: usize) -> (PathBuf, PathBuf) {
    let scene = tmp.join("scene");
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", &frames.to_string(), "--scale", "0.5"],
    );
    let (model, params) = common::scene_camera(&scene);
    let run = tmp.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let db = run.join("database.db");
    run_ok(
        endosfm()
            .args(["-q", "--seed", "7", "extract"])
            .arg(scene.join("video.mp4"))
            .arg("--database")
            .arg(&db)
            .args(["--camera", &model, "--camera-params", &params])
            .args(["--keep-all-frames", "--max-keypoints", "2048"]),
    );
    run_ok(
        endosfm()
            .args(["-q", "--seed", "7", "match", "--database"])
            .arg(&db)
            .args(["--overlap", "6"]),
    );
    (scene, db)
}

#[test]
fn every_other_frame_mapped_the_rest_localised_against_ground_truth() {
    if !pipeline_tools() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let frames = 32;
    let (scene, db) = prepared_scene(tmp.path(), frames);
    let run = db.parent().unwrap().to_path_buf();
    let mut names: Vec<String> = Database::open_read_only(&db)
        .unwrap()
        .images()
        .unwrap()
        .into_iter()
        .map(|i| i.name)
        .collect();
    names.sort();
    assert_eq!(names.len(), frames);
    let list = run.join("keyframes.txt");
    let keyframes: Vec<&String> = names.iter().step_by(2).collect();
    std::fs::write(
        &list,
        keyframes
            .iter()
            .map(|n| format!("{n}\n"))
            .collect::<String>(),
    )
    .unwrap();

    // Unknown names: exit 1 naming the file and the line, nothing written.
    let bad = run.join("bad.txt");
    std::fs::write(&bad, format!("{}\nno_such_frame.png\n", names[0])).unwrap();
    let out = endosfm()
        .args(["map", "--database"])
        .arg(&db)
        .arg("--out")
        .arg(&run)
        .arg("--image-list")
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(
        err.contains("bad.txt: line 2: no image named 'no_such_frame.png'"),
        "{err}"
    );
    assert!(!run.join("sparse/0").exists());

    let out = run_ok(
        endosfm()
            .args(["--seed", "7", "map", "--database"])
            .arg(&db)
            .arg("--out")
            .arg(&run)
            .arg("--image-list")
            .arg(&list)
            .args(["--min-model-size", "5"]),
    );
    eprintln!("{}", String::from_utf8_lossy(&out.stdout));
    let mapped = Reconstruction::read_binary(run.join("sparse/0")).unwrap();
    assert_eq!(mapped.num_registered_images(), keyframes.len());
    assert!(mapped
        .images()
        .values()
        .all(|i| keyframes.contains(&&i.name)));
    let points_before: BTreeMap<u64, endosfm_geometry::nalgebra::Vector3<f64>> = mapped
        .points3d()
        .iter()
        .map(|(&id, p)| (id, p.xyz))
        .collect();

    let out = run_ok(
        endosfm()
            .args(["--seed", "7", "localise"])
            .arg(&db)
            .arg("--sparse")
            .arg(&run),
    );
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!("{stdout}");
    let n_query = frames - keyframes.len();
    assert!(
        stdout.contains(&format!(
            "localised {n_query} of {n_query} frames ({} keyframes mapped)",
            keyframes.len()
        )),
        "{stdout}"
    );

    // The model: every frame registered, points where they were, tracks consistent.
    let rec = Reconstruction::read_binary(run.join("sparse/0")).unwrap();
    rec.validate().unwrap();
    assert_eq!(rec.num_registered_images(), frames);
    assert_eq!(rec.points3d().len(), points_before.len());
    for (id, p) in rec.points3d() {
        assert_eq!(p.xyz, points_before[id]);
    }
    assert!(rec.num_observations() > mapped.num_observations());
    let (ply, _) = endosfm_colmap::ply::read_ply(run.join("sparse/0/points.ply")).unwrap();
    assert_eq!(ply.len(), rec.points3d().len());

    // Accuracy after the Sim3 alignment of the eval crate: localised frames as accurate as the
    // mapped ones, to within a small margin.
    let gt = Reconstruction::read_binary(scene.join("sparse/0")).unwrap();
    let pairs = shared_pose_pairs(&rec, &gt);
    assert_eq!(pairs.len(), frames);
    let t = trajectory_errors(&pairs, &AlignOptions::default()).unwrap();
    let mut shared: Vec<&String> = names.iter().collect();
    shared.sort();
    let (mut key_rot, mut loc_rot, mut key_pos, mut loc_pos) = (vec![], vec![], vec![], vec![]);
    for (k, name) in shared.iter().enumerate() {
        if keyframes.contains(name) {
            key_rot.push(t.rotation_errors_deg[k]);
            key_pos.push(t.position_errors[k]);
        } else {
            loc_rot.push(t.rotation_errors_deg[k]);
            loc_pos.push(t.position_errors[k]);
        }
    }
    let max = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "path {:.2}: keyframes rot mean {:.3} max {:.3} deg, pos mean {:.4}; localised rot mean {:.3} max {:.3} deg, pos mean {:.4} max {:.4}",
        t.reference_path_length,
        mean(&key_rot),
        max(&key_rot),
        mean(&key_pos),
        mean(&loc_rot),
        max(&loc_rot),
        mean(&loc_pos),
        max(&loc_pos)
    );
    assert!(
        max(&loc_rot) < 0.5,
        "localised rotation error {:?}",
        loc_rot
    );
    // Positions: as good as the model's own keyframes (whose accuracy the localisation cannot
    // exceed), and no frame off by more than 2 % of the path.
    assert!(
        mean(&loc_pos) < 1.5 * mean(&key_pos) && max(&loc_pos) < 0.02 * t.reference_path_length,
        "localised position error {:?} on a path of {}",
        loc_pos,
        t.reference_path_length
    );
    assert!(mean(&loc_rot) < 1.5 * mean(&key_rot) + 0.05, "{loc_rot:?}");
    assert!(
        t.ate_fraction_of_path < 0.01,
        "ATE {}",
        t.ate_fraction_of_path
    );

    // frames.csv: the selection's columns kept, a status per frame.
    let (header, rows) = read_csv(&run.join("frames.csv"));
    let col = |n: &str| header.iter().position(|h| h == n).unwrap();
    for c in ["index", "kept", "reason", "sharpness"] {
        col(c);
    }
    assert_eq!(rows.len(), frames);
    let (st, inl, err) = (col("status"), col("inliers"), col("reproj_error_px"));
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for r in &rows {
        assert_eq!(r.len(), header.len());
        *counts.entry(r[st].clone()).or_default() += 1;
        if r[st] == "localised" {
            assert!(r[inl].parse::<usize>().unwrap() >= 30, "{r:?}");
            assert!(r[err].parse::<f64>().unwrap() < 4.0, "{r:?}");
            assert_eq!(r[col("segment")], "0");
        }
        assert_eq!(r[col("reason")], "kept", "the selection's reason is kept");
    }
    assert_eq!(counts["keyframe"], keyframes.len(), "{counts:?}");
    assert_eq!(counts["localised"], n_query, "{counts:?}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("localise.json")).unwrap()).unwrap();
    assert_eq!(summary["num_localised"], n_query);
    assert_eq!(summary["num_keyframes"], keyframes.len());

    // A second run finds nothing to do and keeps the statuses.
    let out = run_ok(endosfm().arg("localise").arg(&db).arg("--sparse").arg(&run));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(&format!(
            "localised 0 of 0 frames ({} keyframes mapped)",
            keyframes.len()
        )),
        "{stdout}"
    );
    let (_, rows2) = read_csv(&run.join("frames.csv"));
    assert_eq!(rows2, rows);

    // The reference client reads the model with every frame registered.
    if require("pycolmap", python().is_some()) {
        let o = std::process::Command::new(python().unwrap())
            .arg("-c")
            .arg(
                "import sys, pycolmap\n\
                 r = pycolmap.Reconstruction(sys.argv[1])\n\
                 print(r.num_reg_images(), r.num_points3D(), r.compute_mean_track_length())",
            )
            .arg(run.join("sparse/0"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Vec<String> = String::from_utf8_lossy(&o.stdout)
            .split_whitespace()
            .map(str::to_string)
            .collect();
        assert_eq!(v[0], frames.to_string(), "{v:?}");
        assert_eq!(v[1], rec.points3d().len().to_string());
        let mtl: f64 = v[2].parse().unwrap();
        assert!((mtl - rec.mean_track_length()).abs() < 1e-9, "{mtl}");
    }
}

#[test]
fn a_database_the_models_do_not_belong_to_fails_and_changes_nothing() {
    use endosfm_sfm::tube::{generate, TubeSpec};
    let tmp = tempfile::tempdir().unwrap();
    let db = tmp.path().join("database.db");
    let problem = generate(&TubeSpec {
        num_frames: 16,
        num_points: 2000,
        ..Default::default()
    });
    problem.write_database(&db).unwrap();
    let list = tmp.path().join("list.txt");
    let names: String = (1..=16)
        .step_by(2)
        .map(|i| format!("frame_{i:06}.png\n"))
        .collect();
    std::fs::write(&list, names).unwrap();
    let out_dir = tmp.path().join("out");
    run_ok(
        endosfm()
            .args(["map", "--min-model-size", "5", "--database"])
            .arg(&db)
            .arg("--out")
            .arg(&out_dir)
            .arg("--image-list")
            .arg(&list),
    );
    let model = out_dir.join("sparse/0/images.bin");
    let before = std::fs::read(&model).unwrap();
    assert_eq!(
        Reconstruction::read_binary(out_dir.join("sparse/0"))
            .unwrap()
            .num_registered_images(),
        8
    );
    // Another database with the same image names: other keypoints.
    let other = tmp.path().join("other.db");
    generate(&TubeSpec {
        num_frames: 16,
        num_points: 2500,
        seed: 9,
        ..Default::default()
    })
    .write_database(&other)
    .unwrap();
    let out = endosfm()
        .arg("localise")
        .arg(&other)
        .arg("--sparse")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(err.contains("not made from this database"), "{err}");
    assert_eq!(std::fs::read(&model).unwrap(), before);

    // The right database: the 8 other frames are localised (the tube's exact matches).
    let out = run_ok(
        endosfm()
            .arg("localise")
            .arg(&db)
            .arg("--sparse")
            .arg(&out_dir),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("localised 8 of 8 frames (8 keyframes mapped)"),
        "{stdout}"
    );
    // No frames.csv: localise.json beside the database anyway.
    assert!(tmp.path().join("localise.json").is_file());
    assert!(!out_dir.join("sparse.old").exists());
    let rec = Reconstruction::read_binary(out_dir.join("sparse/0")).unwrap();
    assert_eq!(rec.num_registered_images(), 16);
    let (rot, ate, path) = common::accuracy(&common::poses(&rec), &problem.poses).unwrap();
    assert!(
        rot < 0.2 && ate < 0.005 * path,
        "rot {rot} ate {ate} path {path}"
    );
}
