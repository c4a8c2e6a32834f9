//! Inputs and options checked before any work (issue #21): camera parameters range-checked
//! before decoding, PLY errors in one line, non-finite network outputs an error naming the frame
//! and the model, and paths that are not UTF-8.

use std::path::Path;
use std::process::Output;

mod common;
use common::{endosfm, ffmpeg_available, ort_available, require, root, stderr};

/// The lines of stderr that start an error report (`error: ...`).
fn error_lines(out: &Output) -> Vec<String> {
    stderr(out)
        .lines()
        .filter(|l| l.starts_with("error:"))
        .map(str::to_string)
        .collect()
}

/// Two 160x128 gray frames (the features crate's test fixture) in `dir`.
fn write_frames(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let src = root().join("crates/features/tests/data/xfeat_fixture.png");
    for i in 0..2 {
        std::fs::copy(&src, dir.join(format!("f{i}.png"))).unwrap();
    }
}

fn extract(input: &Path, db: &Path, extra: &[&str]) -> Output {
    endosfm()
        .arg("extract")
        .arg(input)
        .arg("--database")
        .arg(db)
        .args(["--mask", "none", "--keep-all-frames"])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn extract_rejects_camera_parameters_out_of_range_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    write_frames(&frames);
    let db = tmp.path().join("run/database.db");
    // The frames are 160x128: parameters are checked at that (source) resolution.
    for (model, params, message) in [
        (
            "PINHOLE",
            "-240,240,240,240",
            "--camera-params: focal length fx = -240 must be positive",
        ),
        (
            "PINHOLE",
            "240,0,80,64",
            "--camera-params: focal length fy = 0 must be positive",
        ),
        (
            "SIMPLE_RADIAL",
            "240,-5000,64,0.1",
            "--camera-params: principal point cx = -5000 is outside the image (0..160)",
        ),
        (
            "SIMPLE_PINHOLE",
            "240,80,129",
            "--camera-params: principal point cy = 129 is outside the image (0..128)",
        ),
        (
            "PINHOLE",
            "240,240,80",
            "--camera-params: camera model PINHOLE takes 4 parameters",
        ),
        (
            "KANNALA",
            "1,2,3",
            "--camera: unknown camera model 'KANNALA'",
        ),
    ] {
        let t = std::time::Instant::now();
        let out = extract(
            &frames,
            &db,
            &["--camera", model, "--camera-params", params],
        );
        assert_eq!(out.status.code(), Some(2), "{params}: {}", stderr(&out));
        let errors = error_lines(&out);
        assert!(
            errors.len() == 1 && errors[0].contains(message),
            "{params}: expected '{message}' in:\n{}",
            stderr(&out)
        );
        // Nothing was started: no database, no frames.csv, not even their folder.
        assert!(!db.parent().unwrap().exists(), "{params}");
        assert!(
            t.elapsed().as_secs_f64() < 5.0,
            "{params}: {:?}",
            t.elapsed()
        );
    }
    // The same checks on a calibration file: bad input (exit 1) naming the file, line and camera.
    let cams = tmp.path().join("cameras.txt");
    std::fs::write(&cams, "# calibration\n4 PINHOLE 160 128 0 200 80 64\n").unwrap();
    let out = endosfm()
        .arg("extract")
        .arg(&frames)
        .arg("--database")
        .arg(&db)
        .arg("--camera-file")
        .arg(&cams)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(
        err.contains(&format!(
            "{}:2: camera 4 (160x128): focal length fx = 0 must be positive",
            cams.display()
        )),
        "{err}"
    );
    assert!(!db.parent().unwrap().exists());
}

#[test]
fn extract_checks_a_video_before_decoding_it() {
    if !require("ffmpeg", ffmpeg_available()) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let out = endosfm()
        .args(["-q", "scene", "render"])
        .arg(root().join("scenes/easy_pinhole.toml"))
        .arg("--out")
        .arg(&scene)
        .args(["--frames", "4", "--scale", "0.25"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let db = tmp.path().join("run/database.db");
    let video = scene.join("video.mp4");
    // A crop outside the frame and a bad principal point fail before decoding, naming the option.
    let out = extract(&video, &db, &["--crop", "0,0,5000,5000"]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("crop"), "{}", stderr(&out));
    let out = extract(
        &video,
        &db,
        &["--camera", "PINHOLE", "--camera-params", "100,100,-5000,40"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--camera-params: principal point cx = -5000 is outside the image"),
        "{}",
        stderr(&out)
    );
    assert!(!db.parent().unwrap().exists());
}

#[test]
fn ply_errors_are_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("bad.ply");
    let head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n";
    for (body, message) in [
        (
            format!("{head}property flaot z\nend_header\n1 2 3\n4 5 6\n"),
            "header line 6, column 10, byte offset 81: expected a property type",
        ),
        (
            format!("{head}property float z\nend_header\n1 2 3\n4 x 6\n"),
            "line 9, column 3: expected a number for property 'y' (float), got 'x'",
        ),
    ] {
        std::fs::write(&ply, body).unwrap();
        let out = endosfm()
            .args(["ply", "inspect"])
            .arg(&ply)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
        let err = stderr(&out);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.starts_with(&format!("error: {}: ", ply.display())) && err.contains(message),
            "expected '{message}' in {err}"
        );
        assert!(
            !err.contains("ParseError") && !err.contains("LineCol") && !err.contains('\t'),
            "{err}"
        );
    }
}

/// A SuperPoint-shaped network (outputs `semi` and `desc` at stride 8) of two strided 8x8
/// convolutions; `semi`'s bias is NaN, so every `semi` value is NaN.
fn nan_superpoint(path: &Path) {
    use endosfm_features::onnx::{AttrValue, Dim, Graph, Initializer};
    let mut g = Graph {
        name: "nan".into(),
        ..Default::default()
    };
    let dims = |c: i64, h: &str, w: &str| {
        vec![
            Dim::Fixed(1),
            Dim::Fixed(c),
            Dim::Named(h.into()),
            Dim::Named(w.into()),
        ]
    };
    g.inputs.push(("image".into(), dims(1, "height", "width")));
    for (name, channels, bias) in [("semi", 65, f32::NAN), ("desc", 256, 0.0)] {
        g.initializers.push(Initializer {
            name: format!("{name}.weight"),
            dims: vec![channels, 1, 8, 8],
            data: (0..channels * 64)
                .map(|i| ((i % 7) as f32 - 3.0) * 0.01)
                .collect(),
        });
        g.initializers.push(Initializer {
            name: format!("{name}.bias"),
            dims: vec![channels],
            data: vec![bias; channels as usize],
        });
        g.node(
            "Conv",
            &["image", &format!("{name}.weight"), &format!("{name}.bias")],
            name,
            vec![
                ("kernel_shape", AttrValue::Ints(vec![8, 8])),
                ("strides", AttrValue::Ints(vec![8, 8])),
            ],
        );
        g.outputs
            .push((name.into(), dims(channels, "height_8", "width_8")));
    }
    std::fs::write(path, g.to_model_bytes(17, "endosfm test", &[])).unwrap();
}

#[test]
fn nan_network_outputs_are_an_error_naming_frame_and_model() {
    if !require("ONNX Runtime", ort_available()) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    write_frames(&frames);
    let model = tmp.path().join("nan_superpoint.onnx");
    nan_superpoint(&model);
    let db = tmp.path().join("db.db");
    let out = extract(
        &frames,
        &db,
        &["--model", model.to_str().unwrap(), "--arch", "superpoint"],
    );
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("frame 'f0.png'")
            && err.contains("nan_superpoint.onnx")
            && err.contains("output 'semi' has 20800 non-finite values (NaN or infinite) of 20800"),
        "{err}"
    );
    // Nothing was written for the broken frame.
    let d = endosfm_colmap::Database::open_read_only(&db).unwrap();
    assert!(d.images().unwrap().is_empty());
}

#[cfg(unix)]
#[test]
fn paths_that_are_not_utf8_are_read_and_unusable_names_are_reported() {
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let tmp = tempfile::tempdir().unwrap();
    // A folder whose own name is not UTF-8, holding a frame whose name is not UTF-8 either.
    let frames = tmp.path().join(OsStr::from_bytes(b"in_\xff"));
    write_frames(&frames);
    std::fs::copy(
        frames.join("f0.png"),
        frames.join(OsStr::from_bytes(b"f_\xff.png")),
    )
    .unwrap();
    let db = tmp.path().join("run/db.db");
    // The checks before any work find the folder and read its frames' size.
    let out = extract(
        &frames,
        &db,
        &["--camera", "PINHOLE", "--camera-params", "200,200,80,300"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("principal point cy = 300 is outside the image (0..128)"),
        "{}",
        stderr(&out)
    );
    if !require("ONNX Runtime", ort_available()) {
        return;
    }
    let out = extract(
        &frames,
        &db,
        &[
            "--camera",
            "SIMPLE_PINHOLE",
            "--camera-params",
            "180,80,64",
            "--max-keypoints",
            "50",
        ],
    );
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    // The unusable frame is named (lossily) once, with the reason, and counted in the summary.
    let warnings: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("f_\u{FFFD}.png"))
        .collect();
    assert_eq!(warnings.len(), 1, "{err}");
    assert!(
        warnings[0].contains("not used") && warnings[0].contains("not UTF-8"),
        "{err}"
    );
    assert!(
        err.contains("1 images of the folder not used: file names not UTF-8"),
        "{err}"
    );
    let d = endosfm_colmap::Database::open_read_only(&db).unwrap();
    let mut names: Vec<String> = d.images().unwrap().into_iter().map(|i| i.name).collect();
    names.sort();
    assert_eq!(names, ["f0.png", "f1.png"]);
}
