//! The extraction pipeline end to end: a folder of frames into a COLMAP database, resumed after
//! an interruption, read back by our colmap crate and by pycolmap (the reference client).

// The features crate's helpers (ONNX Runtime, the shipped model), shared rather than copied.
#[path = "../../features/tests/common/mod.rs"]
mod common;

use std::path::Path;

use endosfm_colmap::Database;
use endosfm_controllers::extract::{extract_to_database, read_stats, ExtractJob, MaskSource};
use endosfm_features::{resolve_model, Architecture, ExtractorOptions, SessionOptions};
use endosfm_progress::NoProgress;

/// Writes `n` frames (the fixture image shifted right by 3 px per frame) into `dir`.
fn write_frames(dir: &Path, range: std::ops::Range<usize>) {
    let src = image::open(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../features/tests/data/xfeat_fixture.png"),
    )
    .unwrap()
    .to_luma8();
    let (w, h) = src.dimensions();
    for i in range {
        let img = image::GrayImage::from_fn(w, h, |x, y| {
            *src.get_pixel(x.saturating_sub(3 * i as u32), y)
        });
        img.save(dir.join(format!("img{i:03}.png"))).unwrap();
    }
}

fn job(frames: &Path, db: &Path) -> ExtractJob {
    ExtractJob {
        input: frames.to_path_buf(),
        database: db.to_path_buf(),
        decode: Default::default(),
        camera_model: Some("PINHOLE".into()),
        camera_params: Some("200,200,80,64".into()),
        camera_file: None,
        selection: None,
        frames_csv: None,
        mask: MaskSource::None,
        save_masks: None,
        max_gray: None,
        model: resolve_model(common::xfeat_model().to_str().unwrap(), None).unwrap(),
        extractor: ExtractorOptions {
            session: SessionOptions {
                intra_threads: 2,
                ort_lib: None,
                ..Default::default()
            },
            ..Default::default()
        },
    }
}

fn python() -> Option<std::path::PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| common::workspace().join(".endosfm/venv/bin/python"));
    p.is_file().then_some(p)
}

#[test]
fn extract_resume_and_read_back() {
    if !common::runtime_available("pipeline") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    write_frames(&frames, 0..2);
    let db_path = tmp.path().join("database.db");
    let j = job(&frames, &db_path);
    assert_eq!(j.model.architecture, Architecture::XFeat);
    let s1 = extract_to_database(&j, &NoProgress).unwrap();
    assert_eq!((s1.frames, s1.extracted, s1.resumed), (2, 2, 0));
    assert!(s1.keypoints > 100);

    // "Interrupted" run: a third frame appears; only it is extracted.
    write_frames(&frames, 2..3);
    let s2 = extract_to_database(&j, &NoProgress).unwrap();
    assert_eq!((s2.frames, s2.extracted, s2.resumed), (3, 1, 2));

    // Read back with our COLMAP reader: keypoints are the extractor's + 0.5, descriptors f32.
    let db = Database::open_read_only(&db_path).unwrap();
    let images = db.images().unwrap();
    assert_eq!(
        images.iter().map(|i| i.name.as_str()).collect::<Vec<_>>(),
        ["img000.png", "img001.png", "img002.png"]
    );
    let cams = db.cameras().unwrap();
    assert_eq!(cams.len(), 1);
    assert_eq!(cams[0].camera.params, vec![200.0, 200.0, 80.0, 64.0]);
    let img = image::open(frames.join("img002.png")).unwrap().to_luma8();
    let frame = endosfm_features::GrayFrame::new(160, 128, img.as_raw()).unwrap();
    let mut ex =
        endosfm_features::open_extractor(&j.model.path, Architecture::XFeat, &j.extractor).unwrap();
    let f = ex.extract(&frame, &Default::default()).unwrap();
    let kp = db.keypoints(images[2].image_id).unwrap().unwrap();
    assert_eq!(kp.len(), f.len());
    assert_eq!(kp.xy(0), [f.keypoints[0].x + 0.5, f.keypoints[0].y + 0.5]);
    let d = db.descriptors(images[2].image_id).unwrap().unwrap();
    assert_eq!((d.rows(), d.cols()), (f.len(), 256));
    assert_eq!(d.kind.id(), -1);
    assert_eq!(d.to_f32().unwrap(), f.descriptors);

    // Statistics rows for every frame.
    let stats = read_stats(&db_path).unwrap();
    assert_eq!(stats.len(), 3);
    assert_eq!(stats[2].2, f.len() as u64);
    assert_eq!(stats[2].3, f.specular_keypoints as u64);

    // A second model into the same database is refused.
    let mut other = job(&frames, &db_path);
    other.model.info = None;
    other.model.path = tmp.path().join("copy.onnx");
    std::fs::copy(common::xfeat_model(), &other.model.path).unwrap();
    let e = extract_to_database(&other, &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("holds features of model"), "{e}");

    // pycolmap reads what we wrote.
    let Some(py) = python() else {
        if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
            panic!("pycolmap oracle required");
        }
        eprintln!("skipped: pycolmap check (no Python venv)");
        return;
    };
    let script = format!(
        "import pycolmap, numpy as np\n\
         db = pycolmap.Database.open({db:?})\n\
         ims = sorted(db.read_all_images(), key=lambda i: i.image_id)\n\
         k = db.read_keypoints(ims[2].image_id)\n\
         d = db.read_descriptors(ims[2].image_id)\n\
         print(len(ims), k.shape[0], k.shape[1], repr(float(k[0,0])), repr(float(k[0,1])), d.data.shape[0], d.data.shape[1], d.data.dtype)\n",
        db = db_path.to_str().unwrap()
    );
    let out = std::process::Command::new(py)
        .arg("-c")
        .arg(&script)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8(out.stdout).unwrap();
    let v: Vec<&str> = s.split_whitespace().collect();
    assert_eq!(v[0], "3");
    assert_eq!(v[1].parse::<usize>().unwrap(), f.len());
    assert_eq!(v[3].parse::<f32>().unwrap(), f.keypoints[0].x + 0.5);
    assert_eq!(v[4].parse::<f32>().unwrap(), f.keypoints[0].y + 0.5);
    assert_eq!(v[5].parse::<usize>().unwrap(), f.len());
    eprintln!("pycolmap: {s}");
}

#[test]
fn detected_mask_drops_border_keypoints() {
    if !common::runtime_available("pipeline mask") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    write_frames(&frames, 0..3);
    let mut j = job(&frames, &tmp.path().join("a.db"));
    let all = extract_to_database(&j, &NoProgress).unwrap();
    j.database = tmp.path().join("b.db");
    j.mask = MaskSource::Detect;
    let masked = extract_to_database(&j, &NoProgress).unwrap();
    assert_eq!(masked.extracted, 3);
    assert!(masked.keypoints <= all.keypoints);
    // Every stored keypoint lies on a non-black pixel inside the fixture's image circle
    // (radius 0.48 * 128 around the centre, shifted with the frame content).
    let db = Database::open_read_only(&j.database).unwrap();
    let img = db.images().unwrap();
    let kp = db.keypoints(img[0].image_id).unwrap().unwrap();
    for [x, y] in kp.iter_xy() {
        let (dx, dy) = (x as f64 - 80.0, y as f64 - 64.0);
        assert!(
            (dx * dx + dy * dy).sqrt() < 0.48 * 128.0 + 2.0,
            "keypoint ({x}, {y}) outside the image circle"
        );
    }
    // A mask PNG of the wrong size is a clear error.
    image::GrayImage::new(10, 10)
        .save(tmp.path().join("m.png"))
        .unwrap();
    j.database = tmp.path().join("c.db");
    j.mask = MaskSource::File(tmp.path().join("m.png"));
    let e = extract_to_database(&j, &NoProgress)
        .unwrap_err()
        .to_string();
    assert!(e.contains("m.png"), "{e}");
}
