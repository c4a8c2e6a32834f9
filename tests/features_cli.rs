//! `endosfm extract` and `endosfm model` through the binary.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn endosfm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
}

fn have_runtime() -> bool {
    match endosfm_features::find_library(None) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
                panic!("ONNX Runtime required: {e}");
            }
            eprintln!("skipped: {e}");
            false
        }
    }
}

#[test]
fn model_list_and_info() {
    let out = endosfm().args(["model", "list"]).output().unwrap();
    assert!(out.status.success());
    let s = String::from_utf8(out.stdout).unwrap();
    assert!(
        s.contains("xfeat") && s.contains("Apache-2.0") && s.contains("e-superpoint"),
        "{s}"
    );
    assert!(
        s.contains(&workspace().join("models/xfeat.onnx").display().to_string()),
        "{s}"
    );
    let out = endosfm().args(["model", "info", "xfeat"]).output().unwrap();
    assert!(out.status.success());
    let s = String::from_utf8(out.stdout).unwrap();
    assert!(
        s.contains("outputs:      feats, keypoints, heatmap") && s.contains("opset:        17"),
        "{s}"
    );
    let out = endosfm()
        .args(["model", "info", "nosuch"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown model name"));
    let out = endosfm()
        .args([
            "model",
            "import",
            "/nonexistent.pth",
            "--arch",
            "superpoint",
            "--out",
            "/tmp/x.onnx",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.pth"));
}

fn write_frames(dir: &Path) {
    let src = workspace().join("crates/features/tests/data/xfeat_fixture.png");
    for i in 0..2 {
        std::fs::copy(&src, dir.join(format!("f{i}.png"))).unwrap();
    }
}

/// `endosfm extract FRAMES --database DB` with the test camera, no mask and 100 keypoints, plus
/// `extra`; asserts success.
fn extract_ok(frames: &Path, db: &Path, extra: &[&OsStr]) {
    let out = endosfm()
        .args(["--threads", "2", "extract"])
        .arg(frames)
        .arg("--database")
        .arg(db)
        .args(["--camera", "SIMPLE_PINHOLE", "--camera-params", "180,80,64"])
        .args(["--mask", "none", "--max-keypoints", "100"])
        .args(extra)
        .env_remove("ORT_DYLIB_PATH")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn extract_into_database_and_runtime_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    write_frames(&frames);
    let db = tmp.path().join("db.db");
    // A missing runtime library: exit 1, the fix named, no database created.
    let out = endosfm()
        .arg("extract")
        .arg(&frames)
        .arg("--database")
        .arg(&db)
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so.1.31.1")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("scripts/setup.sh") && err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
    assert!(!db.exists());
    if !have_runtime() {
        return;
    }
    // Two identical frames in a folder: a curated set keeps both (no --keep-all-frames needed);
    // the motion check of a video would drop the second one.
    let save_masks = tmp.path().join("masks");
    extract_ok(
        &frames,
        &db,
        &[OsStr::new("--save-masks"), save_masks.as_os_str()],
    );
    let d = endosfm_colmap::Database::open_read_only(&db).unwrap();
    let images = d.images().unwrap();
    assert_eq!(images.len(), 2);
    for im in &images {
        let k = d.keypoints(im.image_id).unwrap().unwrap();
        assert_eq!(k.len(), 100);
        assert_eq!(d.descriptors(im.image_id).unwrap().unwrap().cols(), 256);
    }
    assert_eq!(
        d.cameras().unwrap()[0].camera.params,
        vec![180.0, 80.0, 64.0]
    );
    // --save-masks: the endoscope mask, and per frame the specularity picture and COLMAP's mask
    // (named <image name>.png), all of the frame's size.
    let masks = tmp.path().join("masks");
    // A PNG's IHDR holds width and height, big-endian, at bytes 16..24.
    let size = |p: &Path| {
        let b = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        (be(16), be(20))
    };
    let frame_size = size(&frames.join("f0.png"));
    assert_eq!(size(&masks.join("endoscope_mask.png")), frame_size);
    for i in 0..2 {
        for sub in ["specular", "colmap"] {
            assert_eq!(
                size(&masks.join(sub).join(format!("f{i}.png.png"))),
                frame_size
            );
        }
    }
    // A folder's selection is off, yet every frame is measured and logged: the identical second
    // frame shows zero motion, and both are kept.
    let csv = std::fs::read_to_string(tmp.path().join("frames.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 2, "{csv}");
    assert!(rows.iter().all(|r| r[2] == "1" && r[3] == "kept"), "{csv}");
    assert_eq!(rows[1][8], "0.000", "{csv}");
    // Asking for selection on a folder (--min-motion) drops the static frame, with its reason.
    let db2 = tmp.path().join("db2.db");
    let csv2 = tmp.path().join("frames2.csv");
    extract_ok(
        &frames,
        &db2,
        &[
            OsStr::new("--frames-csv"),
            csv2.as_os_str(),
            OsStr::new("--min-motion"),
            OsStr::new("1"),
        ],
    );
    let images = endosfm_colmap::Database::open_read_only(&db2)
        .unwrap()
        .images()
        .unwrap();
    assert_eq!(images.len(), 1);
    let csv2 = std::fs::read_to_string(&csv2).unwrap();
    let row2: Vec<&str> = csv2.lines().nth(2).unwrap().split(',').collect();
    assert_eq!((row2[2], row2[3]), ("0", "too_little_motion"), "{csv2}");
    // Usage error: a selection threshold out of range.
    let out = endosfm()
        .arg("extract")
        .arg(&frames)
        .arg("--database")
        .arg(&db)
        .args(["--blur-ratio", "2"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--blur-ratio"));
    // Usage error: bad --max-gray.
    let out = endosfm()
        .arg("extract")
        .arg(&frames)
        .arg("--database")
        .arg(&db)
        .args(["--max-gray", "3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
