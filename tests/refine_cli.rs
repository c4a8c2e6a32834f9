//! `endosfm refine` on bad input: a clear error naming what is wrong, and the database untouched.

use std::path::Path;
use std::process::Command;

use endosfm_colmap::{Database, Keypoints, TwoViewConfig, TwoViewGeometry};
use endosfm_geometry::{Camera, CameraModelId};

fn endosfm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
}

/// A database of two 64x64 images with a verified pair of 20 matches.
fn database(path: &Path) {
    let mut db = Database::create(path).unwrap();
    let camera = Camera::new(CameraModelId::Pinhole, 64, 64, vec![60.0, 60.0, 32.0, 32.0]).unwrap();
    db.write(|w| {
        let cam = w.add_camera(&camera, true)?;
        let xy: Vec<[f32; 2]> = (0..20)
            .map(|i| [10.0 + 2.0 * i as f32, 20.0 + i as f32])
            .collect();
        for name in ["a.png", "b.png"] {
            let id = w.add_image(name, cam)?;
            w.write_keypoints(id, &Keypoints::from_xy(&xy))?;
        }
        let inliers: Vec<[u32; 2]> = (0..20).map(|i| [i, i]).collect();
        w.write_two_view_geometry(
            1,
            2,
            &TwoViewGeometry::new(TwoViewConfig::Calibrated, inliers),
        )
    })
    .unwrap();
}

/// `endosfm -q refine INPUT --database DB EXTRA...`: its exit code and stderr.
fn refine(input: &Path, db: &Path, extra: &[&str]) -> (Option<i32>, String) {
    let out = endosfm()
        .args(["-q", "refine"])
        .arg(input)
        .arg("--database")
        .arg(db)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn keypoints(path: &Path) -> Vec<Vec<f32>> {
    let db = Database::open_read_only(path).unwrap();
    (1..=2)
        .map(|id| db.keypoints(id).unwrap().unwrap().data().to_vec())
        .collect()
}

#[test]
fn refine_reports_bad_input_clearly_and_leaves_the_database() {
    let tmp = tempfile::tempdir().unwrap();
    let db = tmp.path().join("database.db");
    database(&db);
    let before = keypoints(&db);

    // No such input.
    let (code, stderr) = refine(&tmp.path().join("missing.mp4"), &db, &[]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("missing.mp4: no such video file"),
        "{stderr}"
    );

    // Frames of another size than the database's camera (e.g. a different --max-side).
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for name in ["a.png", "b.png"] {
        endosfm_video::image::GrayImage::from_pixel(32, 32, endosfm_video::image::Luma([90]))
            .save(frames.join(name))
            .unwrap();
    }
    let (code, stderr) = refine(&frames, &db, &["--mask", "none"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("frame 'a.png' is 32x32 but its camera in the database is 64x64"),
        "{stderr}"
    );

    // Bad option values are usage errors.
    let (code, stderr) = refine(&frames, &db, &["--max-shift", "0"]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("max shift"), "{stderr}");
    let (code, stderr) = refine(&frames, &db, &["--whole-pair-min-e-f-ratio", "1.5"]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("E/F inlier ratio must be in 0..=1"),
        "{stderr}"
    );

    assert_eq!(
        keypoints(&db),
        before,
        "a failed refinement changed the keypoints"
    );
}
