//! `endosfm db info`, `endosfm export` and `endosfm ply inspect` on files with known contents.

use std::path::Path;
use std::process::Command;

use endosfm_colmap::{
    Database, Image, Keypoints, Point2D, Reconstruction, TrackElement, TwoViewConfig,
    TwoViewGeometry,
};
use endosfm_geometry::nalgebra;
use endosfm_geometry::{Camera, CameraModelId, Rigid3};

fn endosfm(args: &[&dyn AsRef<std::ffi::OsStr>]) -> (i32, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_endosfm"));
    for a in args {
        c.arg(a);
    }
    let out = c.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn model() -> Reconstruction {
    let mut r = Reconstruction::new();
    r.add_camera(
        1,
        Camera::new(
            CameraModelId::SimplePinhole,
            640,
            480,
            vec![500.0, 320.0, 240.0],
        )
        .unwrap(),
    );
    for id in 1..=3u32 {
        let pts = (0..4)
            .map(|k| Point2D::new(10.0 * k as f64 + 0.5, 20.5))
            .collect();
        r.add_image(Image::new(id, 1, format!("f{id}.png"), pts))
            .unwrap();
        let t = nalgebra::Vector3::new(id as f64, 0.0, 0.0);
        r.register_image(id, Rigid3::new(nalgebra::UnitQuaternion::identity(), t))
            .unwrap();
    }
    for k in 0..4u32 {
        let track = (1..=3)
            .map(|image_id| TrackElement {
                image_id,
                point2d_idx: k,
            })
            .collect();
        r.add_point3d(
            nalgebra::Vector3::new(k as f64, 2.0 * k as f64, 10.0),
            [10 * k as u8, 0, 255],
            track,
        )
        .unwrap();
    }
    r
}

#[test]
fn db_info_reports_exact_counts() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("database.db");
    let mut db = Database::create(&path).unwrap();
    db.write(|w| {
        let c = w.add_camera(
            &Camera::default_guess(CameraModelId::OpenCvFisheye, 1440, 1080),
            true,
        )?;
        for i in 0..3u32 {
            let id = w.add_image(&format!("{i}.png"), c)?;
            w.write_keypoints(id, &Keypoints::from_xy(&vec![[1.5, 2.5]; 10 + i as usize]))?;
        }
        w.write_matches(1, 2, &[[0, 0], [1, 1], [2, 2]])?;
        w.write_matches(3, 2, &[[0, 0]])?;
        w.write_two_view_geometry(
            1,
            2,
            &TwoViewGeometry::new(TwoViewConfig::Calibrated, vec![[0, 0], [1, 1]]),
        )
    })
    .unwrap();
    drop(db);
    let (code, out, err) = endosfm(&[&"db", &"info", &path]);
    assert_eq!(code, 0, "{err}");
    for want in [
        "schema: COLMAP 4.2.1 schema (user_version 4020100)",
        "cameras: 1 (OPENCV_FISHEYE: 1)",
        "images: 3",
        "rigs: 1, frames: 3 (complete, one rig per camera and one frame per image)",
        "keypoints: 33 in 3 images (per image min 10, mean 11.0, max 12); 2 cols: 3 images",
        "matches: 2 pairs, 4 matches (per pair min 1, mean 2.0, max 3)",
        "two-view geometries: 1 pairs, 2 inliers (per pair min 2, mean 2.0, max 2); CALIBRATED: 1",
        "inlier ratio: 0.500",
    ] {
        assert!(out.contains(want), "missing '{want}' in:\n{out}");
    }
    let bogus = d.path().join("other.db");
    std::fs::write(
        &bogus,
        b"SQLite format 3\0 but not really a database file, just some bytes",
    )
    .unwrap();
    let (code, _, err) = endosfm(&[&"db", &"info", &bogus]);
    assert_eq!(code, 1);
    assert!(
        err.contains("other.db") && err.contains("not a COLMAP database"),
        "{err}"
    );
}

#[test]
fn export_converts_between_formats() {
    let d = tempfile::tempdir().unwrap();
    let bin = d.path().join("sparse/0");
    model().write_binary(&bin).unwrap();
    let txt = d.path().join("txt");
    let (code, out, err) = endosfm(&[&"export", &bin, &"--format", &"colmap-txt", &"--out", &txt]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("1 cameras, 3 registered images, 4 points, mean track length 3.00"),
        "{out}"
    );
    let back = Reconstruction::read_text(&txt).unwrap();
    assert_eq!(back.points3d(), model().points3d());
    let bin2 = d.path().join("bin2");
    assert_eq!(
        endosfm(&[&"export", &txt, &"--format", &"colmap-bin", &"--out", &bin2]).0,
        0
    );
    for f in ["cameras.bin", "images.bin", "points3D.bin"] {
        assert_eq!(
            std::fs::read(bin.join(f)).unwrap(),
            std::fs::read(bin2.join(f)).unwrap(),
            "{f}"
        );
    }
    let ply = d.path().join("out/points.ply");
    assert_eq!(
        endosfm(&[&"export", &bin, &"--format", &"ply", &"--out", &ply]).0,
        0
    );
    let png = d.path().join("preview.png");
    let (code, out, err) = endosfm(&[&"ply", &"inspect", &ply, &"--png", &png, &"--panel", &"128"]);
    assert_eq!(code, 0, "{err}");
    for want in [
        "element vertex: 4 (float x, float y, float z, uchar red, uchar green, uchar blue)",
        "vertices: 4",
        "bounding box: min (0.000000, 0.000000, 10.000000) max (3.000000, 6.000000, 10.000000)",
        "centroid: (1.500000, 3.000000, 10.000000)",
        "colour: mean (15.0, 0.0, 255.0)",
        "nearest-neighbour spacing (4 points): mean 2.236068",
        "preview:",
    ] {
        assert!(out.contains(want), "missing '{want}' in:\n{out}");
    }
    assert!(std::fs::read(&png)
        .unwrap()
        .starts_with(b"\x89PNG\r\n\x1a\n"));
}

#[test]
fn corrupt_inputs_exit_1_naming_file_and_offset() {
    let d = tempfile::tempdir().unwrap();
    let bin = d.path().join("m");
    model().write_binary(&bin).unwrap();
    let images = bin.join("images.bin");
    let len = std::fs::metadata(&images).unwrap().len();
    let data = std::fs::read(&images).unwrap();
    std::fs::write(&images, &data[..len as usize - 5]).unwrap();
    let (code, _, err) = endosfm(&[
        &"export",
        &bin,
        &"--format",
        &"ply",
        &"--out",
        &d.path().join("x.ply"),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("images.bin: image 3 of 3") && err.contains("byte offset"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
    let ply = d.path().join("lies.ply");
    std::fs::write(&ply, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n").unwrap();
    let (code, _, err) = endosfm(&[&"ply", &"inspect", &ply]);
    assert_eq!(code, 1);
    assert!(
        err.contains("lies.ply") && err.contains("vertex' 3 of 3") && err.contains("byte offset"),
        "{err}"
    );
    let missing = Path::new("/nonexistent/model_dir");
    let (code, _, err) = endosfm(&[
        &"export",
        &missing,
        &"--format",
        &"ply",
        &"--out",
        &d.path().join("y.ply"),
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("model_dir"), "{err}");
}
