use super::*;
use endosfm_geometry::CameraModelId;
use nalgebra::UnitQuaternion;

fn te(image_id: u32, point2d_idx: u32) -> TrackElement {
    TrackElement {
        image_id,
        point2d_idx,
    }
}

pub(crate) fn sample() -> Reconstruction {
    let mut r = Reconstruction::new();
    r.add_camera(
        1,
        Camera::new(
            CameraModelId::OpenCvFisheye,
            1440,
            1080,
            vec![
                717.21, 717.48, 735.36, 552.80, -0.13893, -0.0012396, 0.00091258, -4.07e-5,
            ],
        )
        .unwrap(),
    );
    r.add_camera(
        3,
        Camera::new(
            CameraModelId::SimpleRadial,
            640,
            480,
            vec![500.0, 320.0, 240.0, 1.0 / 3.0],
        )
        .unwrap(),
    );
    for id in 1..=4u32 {
        let pts = (0..5)
            .map(|k| Point2D::new(10.5 + k as f64 * 100.0 + id as f64 / 7.0, 20.25 * k as f64))
            .collect();
        r.add_image(Image::new(
            id,
            if id == 4 { 3 } else { 1 },
            format!("frame_{id:04}.png"),
            pts,
        ))
        .unwrap();
        if id != 2 {
            let q = UnitQuaternion::from_euler_angles(0.1 * id as f64, -0.3, 0.7 / id as f64);
            r.register_image(
                id,
                Rigid3::new(q, Vector3::new(id as f64 / 3.0, -1e-9, 5.0)),
            )
            .unwrap();
        }
    }
    r.add_point3d(
        Vector3::new(0.1, 0.2, 1.0 / 3.0),
        [255, 0, 7],
        vec![te(1, 0), te(3, 1), te(4, 4)],
    )
    .unwrap();
    r.add_point3d(
        Vector3::new(-1e-20, 2.5e7, -3.0),
        [1, 2, 3],
        vec![te(3, 0), te(1, 2)],
    )
    .unwrap();
    r
}

fn same(a: &Reconstruction, b: &Reconstruction) {
    assert_eq!(a.cameras, b.cameras);
    let reg: Vec<&Image> = a.images().values().filter(|i| i.is_registered()).collect();
    assert_eq!(reg.len(), b.images().len());
    for i in reg {
        let j = b.image(i.image_id).unwrap();
        assert_eq!(
            (i.camera_id, &i.name, &i.points2d),
            (j.camera_id, &j.name, &j.points2d)
        );
        let (p, q) = (i.cam_from_world.unwrap(), j.cam_from_world.unwrap());
        assert_eq!(p.translation, q.translation);
        assert!(p.rotation.angle_to(&q.rotation) < 1e-15);
    }
    assert_eq!(a.points3d(), b.points3d());
}

#[test]
fn binary_and_text_round_trip() {
    let mut r = sample();
    r.deregister_image(2).unwrap();
    let d = tempfile::tempdir().unwrap();
    r.write_binary(d.path().join("bin")).unwrap();
    r.write_text(d.path().join("txt")).unwrap();
    let b = Reconstruction::read(d.path().join("bin")).unwrap();
    let t = Reconstruction::read(d.path().join("txt")).unwrap();
    same(&r, &b);
    same(&r, &t);
    b.validate().unwrap();
    assert_eq!(b.frames.len(), 3);
    assert_eq!(b.rigs.len(), 2);
    // Re-writing what was read gives identical bytes (rigs/frames are now stored ones).
    let d2 = tempfile::tempdir().unwrap();
    b.write_binary(d2.path()).unwrap();
    for f in [
        "cameras.bin",
        "images.bin",
        "points3D.bin",
        "rigs.bin",
        "frames.bin",
    ] {
        assert_eq!(
            std::fs::read(d.path().join("bin").join(f)).unwrap(),
            std::fs::read(d2.path().join(f)).unwrap(),
            "{f}"
        );
    }
    t.write_text(d2.path()).unwrap();
    for f in [
        "cameras.txt",
        "images.txt",
        "points3D.txt",
        "rigs.txt",
        "frames.txt",
    ] {
        assert_eq!(
            std::fs::read_to_string(d.path().join("txt").join(f)).unwrap(),
            std::fs::read_to_string(d2.path().join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn text_layout_is_colmaps() {
    let files = sample().to_text_files().unwrap();
    let get = |n: &str| files.iter().find(|(f, _)| *f == n).unwrap().1.clone();
    let cams = get("cameras.txt");
    assert!(cams.contains("\n1 OPENCV_FISHEYE 1440 1080 717.21000000000004 717.48000000000002 735.36000000000001 552.79999999999995 -0.13893 -0.0012396 0.00091257999999999997 -4.07e-05\n"), "{cams}");
    assert!(cams.contains("\n3 SIMPLE_RADIAL 640 480 500 320 240 0.33333333333333331\n"));
    let images = get("images.txt");
    assert!(
        images.contains("# Number of images: 3, mean observations per image: 1.6666666666666667\n"),
        "{images}"
    );
    assert!(
        images.contains(" 1 frame_0001.png\n10.642857142857142 0 1 110.64285714285714 20.25 -1 "),
        "{images}"
    );
    let points = get("points3D.txt");
    assert!(
        points.contains("\n2 -9.9999999999999995e-21 25000000 -3 1 2 3 -1 3 0 1 2\n"),
        "{points}"
    );
}

fn write_bytes(files: &[(&'static str, Vec<u8>)], dir: &Path) {
    for (n, b) in files {
        std::fs::write(dir.join(n), b).unwrap();
    }
}

#[test]
fn truncated_and_corrupt_binary_files_are_errors_with_offsets() {
    let files = sample().to_binary_files();
    let d = tempfile::tempdir().unwrap();
    let images = files
        .iter()
        .find(|(n, _)| *n == "images.bin")
        .unwrap()
        .1
        .clone();
    // Every truncation of images.bin is an error naming the file (never a panic).
    let get = |n: &str| files.iter().find(|(f, _)| *f == n).unwrap().1.clone();
    let (cameras, points3d, rigs, frames) = (
        get("cameras.bin"),
        get("points3D.bin"),
        get("rigs.bin"),
        get("frames.bin"),
    );
    for cut in 0..images.len() {
        let bytes = BinaryModelBytes {
            cameras: &cameras,
            images: &images[..cut],
            points3d: &points3d,
            rigs: Some(&rigs),
            frames: Some(&frames),
        };
        let e = Reconstruction::from_binary_bytes(d.path(), &bytes)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("images.bin") && e.contains("byte offset"),
            "cut {cut}: {e}"
        );
    }
    // A huge count is rejected before allocating.
    let mut f = files.clone();
    f.iter_mut().find(|(n, _)| *n == "points3D.bin").unwrap().1[..8]
        .copy_from_slice(&u64::MAX.to_le_bytes());
    write_bytes(&f, d.path());
    let e = Reconstruction::read_binary(d.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("points3D.bin")
            && e.contains("byte offset 0")
            && e.contains("number of 3D points"),
        "{e}"
    );
    // An unknown camera model names the record and the model field's offset (8 + 4).
    let mut f = files.clone();
    f.iter_mut().find(|(n, _)| *n == "cameras.bin").unwrap().1[12..16]
        .copy_from_slice(&99i32.to_le_bytes());
    write_bytes(&f, d.path());
    let e = Reconstruction::read_binary(d.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cameras.bin: camera 1 of 2, byte offset 12: unknown camera model id 99"),
        "{e}"
    );
    // A track element pointing at a 2D point that does not reference the point.
    let mut f = files.clone();
    let pts = &mut f.iter_mut().find(|(n, _)| *n == "points3D.bin").unwrap().1;
    // First point: 8 count + 8 id + 24 xyz + 3 rgb + 8 error + 8 len = 59, then (image_id, idx).
    pts[59 + 4..59 + 8].copy_from_slice(&3u32.to_le_bytes());
    write_bytes(&f, d.path());
    let e = Reconstruction::read_binary(d.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("points3D.bin: 3D point 1 of 2, byte offset 59"),
        "{e}"
    );
}

#[test]
fn cameras_without_pixels_are_rejected_naming_file_and_camera() {
    let files = sample().to_binary_files();
    let d = tempfile::tempdir().unwrap();
    // The first camera (id 1): count (8), camera_id (4), model (4), width at 16, height at 24.
    for (at, size) in [(16, "0x1080"), (24, "1440x0")] {
        let mut f = files.clone();
        f.iter_mut().find(|(n, _)| *n == "cameras.bin").unwrap().1[at..at + 8]
            .copy_from_slice(&0u64.to_le_bytes());
        write_bytes(&f, d.path());
        let e = Reconstruction::read_binary(d.path())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!(
                "cameras.bin: camera 1 of 2, byte offset 16: camera_id 1: image size {size} is empty"
            )),
            "{e}"
        );
    }
    let t = tempfile::tempdir().unwrap();
    sample().write_text(t.path()).unwrap();
    let p = t.path().join("cameras.txt");
    let s = std::fs::read_to_string(&p)
        .unwrap()
        .replace("SIMPLE_RADIAL 640 480", "SIMPLE_RADIAL 0 480");
    std::fs::write(&p, s).unwrap();
    let e = Reconstruction::read_text(t.path()).unwrap_err().to_string();
    assert!(
        e.contains("cameras.txt:5: camera 3: image size 0x480 is empty"),
        "{e}"
    );
}

#[test]
fn text_errors_name_the_line() {
    let d = tempfile::tempdir().unwrap();
    sample().write_text(d.path()).unwrap();
    let p = d.path().join("cameras.txt");
    let s = std::fs::read_to_string(&p).unwrap().replace(
        "SIMPLE_RADIAL 640 480 500 320 240 0.33333333333333331",
        "SIMPLE_RADIAL 640 480 500 320",
    );
    std::fs::write(&p, s).unwrap();
    let e = Reconstruction::read_text(d.path()).unwrap_err().to_string();
    assert!(e.contains("cameras.txt:5: camera 3: missing PARAMS"), "{e}");
}

#[test]
fn dangling_links_are_found() {
    let mut files = sample().to_binary_files();
    // Drop the second point from points3D.bin: images still reference it.
    let pts = &mut files
        .iter_mut()
        .find(|(n, _)| *n == "points3D.bin")
        .unwrap()
        .1;
    let first_len = 8 + 24 + 3 + 8 + 8 + 3 * 8;
    pts.truncate(8 + first_len);
    pts[..8].copy_from_slice(&1u64.to_le_bytes());
    let d = tempfile::tempdir().unwrap();
    write_bytes(&files, d.path());
    let e = Reconstruction::read_binary(d.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("images.bin: image 1 of 3 (image_id 1), byte offset 8")
            && e.contains("3D point 2"),
        "{e}"
    );
}

#[test]
fn text_models_refuse_names_with_spaces() {
    let mut r = sample();
    r.add_image(Image::new(9, 1, "has space.png", vec![]))
        .unwrap();
    r.register_image(9, Rigid3::identity()).unwrap();
    assert!(r
        .to_text_files()
        .unwrap_err()
        .to_string()
        .contains("has space.png"));
    let d = tempfile::tempdir().unwrap();
    r.write_binary(d.path()).unwrap();
    assert_eq!(
        Reconstruction::read_binary(d.path())
            .unwrap()
            .image(9)
            .unwrap()
            .name,
        "has space.png"
    );
}
