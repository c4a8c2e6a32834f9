//! Point colours of `endosfm map --image-path` against exact truth.
//!
//! A tube problem gives every keypoint its ground-truth 3D point. Each frame is painted so that
//! the 2x2 pixel block around every keypoint (the four pixel centres bilinear interpolation reads)
//! has the colour of that keypoint's true point: every sample of a point is then exactly its
//! colour, whatever the interpolation weights, and so is the mean. Points whose blocks collide
//! with another point's, or whose track mixes true points, have no single truth and are skipped.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

use endosfm_colmap::ply::read_ply;
use endosfm_colmap::Reconstruction;
use endosfm_sfm::tube::{generate, TubeProblem, TubeSpec};
use endosfm_video::image::{Rgb, RgbImage};

fn python() -> Option<std::path::PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or(Path::new(env!("CARGO_MANIFEST_DIR")).join(".endosfm/venv/bin/python"));
    if p.is_file() {
        return Some(p);
    }
    assert!(
        std::env::var("ENDOSFM_REQUIRE_ORACLES").map_or(true, |v| v != "1"),
        "pycolmap is required (ENDOSFM_REQUIRE_ORACLES=1)"
    );
    eprintln!("pycolmap comparison skipped: no Python oracle (scripts/setup.sh --test)");
    None
}

/// pycolmap's colour extraction on our model: point id -> colour.
const PYCOLMAP_COLORS: &str = r#"
import json, sys, pycolmap
r = pycolmap.Reconstruction(sys.argv[1])
r.extract_colors_for_all_images(sys.argv[2])
print(json.dumps({str(i): [int(c) for c in p.color] for i, p in r.points3D.items()}))
"#;

const BACKGROUND: [u8; 3] = [10, 20, 30];

fn color_of(point: usize) -> [u8; 3] {
    [
        (point * 37 % 200 + 40) as u8,
        (point * 91 % 200 + 40) as u8,
        (point * 53 % 200 + 40) as u8,
    ]
}

/// The four pixels bilinear interpolation reads at COLMAP coordinates (x, y).
fn block(x: f32, y: f32) -> [(i64, i64); 4] {
    let (u, v) = (
        (x as f64 - 0.5).floor() as i64,
        (y as f64 - 0.5).floor() as i64,
    );
    [(u, v), (u + 1, v), (u, v + 1), (u + 1, v + 1)]
}

/// Writes frame_NNNNNN.png for every image; returns the true points with colliding blocks.
fn paint_frames(problem: &TubeProblem, dir: &Path) -> BTreeSet<usize> {
    std::fs::create_dir_all(dir).unwrap();
    let (w, h) = (problem.camera.width as u32, problem.camera.height as u32);
    let mut ambiguous = BTreeSet::new();
    for (&id, kps) in &problem.keypoints {
        let mut owner: BTreeMap<(i64, i64), Option<usize>> = BTreeMap::new();
        for &(xy, gt) in kps {
            for px in block(xy.x as f32, xy.y as f32) {
                if let Some(prev) = owner.insert(px, gt) {
                    if prev != gt {
                        ambiguous.extend(prev);
                        ambiguous.extend(gt);
                    }
                }
            }
        }
        let mut img = RgbImage::from_pixel(w, h, Rgb(BACKGROUND));
        for ((i, j), gt) in owner {
            if i >= 0 && j >= 0 && (i as u32) < w && (j as u32) < h {
                // Clutter keypoints (no true point) get the background.
                img.put_pixel(i as u32, j as u32, Rgb(gt.map_or(BACKGROUND, color_of)));
            }
        }
        img.save(dir.join(format!("frame_{id:06}.png"))).unwrap();
    }
    ambiguous
}

fn map(db: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(["map", "--database"])
        .arg(db)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// A 14-frame tube written as dir/database.db.
fn tube_database() -> (tempfile::TempDir, TubeProblem, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let problem = generate(&TubeSpec {
        num_frames: 14,
        num_points: 3000,
        seed: 4,
        ..Default::default()
    });
    let db = dir.path().join("database.db");
    problem.write_database(&db).unwrap();
    (dir, problem, db)
}

#[test]
fn point_colours_are_the_mean_of_the_observed_pixels() {
    let (dir, problem, db) = tube_database();
    let images = dir.path().join("images");
    let ambiguous = paint_frames(&problem, &images);

    let out = dir.path().join("out");
    let o = map(&db, &out, &["--image-path", images.to_str().unwrap()]);
    eprintln!("{}", String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success());
    let rec = Reconstruction::read_binary(out.join("sparse/0")).unwrap();
    assert_eq!(rec.num_registered_images(), 14);
    let (mut checked, mut skipped) = (0, 0);
    for (&pid, p) in rec.points3d() {
        let truths: BTreeSet<Option<usize>> = p
            .track
            .iter()
            .map(|t| problem.keypoints[&t.image_id][t.point2d_idx as usize].1)
            .collect();
        let single = match truths.iter().collect::<Vec<_>>()[..] {
            [Some(k)] if !ambiguous.contains(k) => Some(*k),
            _ => None,
        };
        let Some(k) = single else {
            skipped += 1;
            continue;
        };
        assert_eq!(p.color, color_of(k), "point {pid} (true point {k})");
        checked += 1;
    }
    eprintln!("{checked} points checked exactly, {skipped} without a single truth");
    assert!(
        checked > 2 * skipped && checked > 500,
        "{checked} vs {skipped}"
    );

    // points.ply carries the same colours, in point-id order.
    let (cloud, _) = read_ply(out.join("sparse/0/points.ply")).unwrap();
    let colors: Vec<[u8; 3]> = rec.points3d().values().map(|p| p.color).collect();
    assert_eq!(cloud.colors.as_deref(), Some(&colors[..]));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["colors"]["source"], "image-path");
    assert_eq!(summary["colors"]["images_read"], 14);
    assert_eq!(summary["colors"]["points_colored"], rec.points3d().len());

    // Side by side with COLMAP's own colour extraction on the same model and images.
    if let Some(py) = python() {
        let o = Command::new(py)
            .args(["-c", PYCOLMAP_COLORS])
            .arg(out.join("sparse/0"))
            .arg(&images)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let theirs: BTreeMap<String, [u8; 3]> = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(theirs.len(), rec.points3d().len());
        for (&pid, p) in rec.points3d() {
            assert_eq!(
                theirs[&pid.to_string()],
                p.color,
                "point {pid}: pycolmap vs ours"
            );
        }
    }

    // Without images the points stay grey.
    let grey = dir.path().join("grey");
    assert!(map(&db, &grey, &[]).status.success());
    let rec = Reconstruction::read_binary(grey.join("sparse/0")).unwrap();
    assert!(rec.points3d().values().all(|p| p.color == [128; 3]));
}

#[test]
fn bad_image_paths_are_clear_errors() {
    let (dir, problem, db) = tube_database();

    let o = map(
        &db,
        &dir.path().join("a"),
        &["--image-path", "/nonexistent/images"],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("/nonexistent/images: not a folder"),
        "{stderr}"
    );

    // A folder without any of the model's images.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = map(
        &db,
        &dir.path().join("b"),
        &["--image-path", empty.to_str().unwrap()],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("none of the 14 registered images"),
        "{stderr}"
    );

    // Frames at another resolution than the keypoints (e.g. before --max-side).
    let small = dir.path().join("small");
    std::fs::create_dir_all(&small).unwrap();
    for id in problem.keypoints.keys() {
        RgbImage::new(320, 240)
            .save(small.join(format!("frame_{id:06}.png")))
            .unwrap();
    }
    let o = map(
        &db,
        &dir.path().join("c"),
        &["--image-path", small.to_str().unwrap()],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("is 320x240 but its camera (and keypoints) are 640x480"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"));
}
