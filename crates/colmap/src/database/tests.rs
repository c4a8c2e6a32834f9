use super::*;
use crate::features::{f32_blob, mat3_blob, u32_pairs_blob};
use endosfm_geometry::CameraModelId;
use nalgebra::{UnitQuaternion, Vector3};
use rusqlite::params;

fn cam() -> Camera {
    Camera::new(
        CameraModelId::OpenCvFisheye,
        1440,
        1080,
        vec![
            717.21, 717.48, 735.36, 552.80, -0.13893, -0.0012396, 0.00091258, -4.07e-5,
        ],
    )
    .unwrap()
}

#[test]
fn pair_ids_match_colmap() {
    assert_eq!(pair_id(1, 2), 2147483649);
    assert_eq!(pair_id(2, 1), 2147483649);
    assert_eq!(image_ids_from_pair_id(2147483649), (1, 2));
    assert_eq!(image_ids_from_pair_id(pair_id(70000, 3)), (3, 70000));
}

fn tmp() -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("database.db");
    (d, p)
}

fn full_geometry() -> TwoViewGeometry {
    let mut g = TwoViewGeometry::new(TwoViewConfig::Calibrated, vec![[0, 1], [2, 3], [5, 4]]);
    g.f = Some(Matrix3::new(
        0.0, -1.0, 0.5, 1.0, 0.0, -0.25, -0.5, 0.25, 0.0,
    ));
    g.e = Some(Matrix3::new(
        0.1, -1.0, 0.5, 1.0, 0.2, -0.25, -0.5, 0.25, 0.3,
    ));
    g.h = Some(Matrix3::new(1.0, 0.1, 3.0, -0.1, 1.0, 2.0, 0.001, 0.0, 1.0));
    g.cam2_from_cam1 = Some(Rigid3::new(
        UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        Vector3::new(0.5, -0.1, 0.8),
    ));
    g.camera1 = Some(DbCamera {
        camera_id: 1,
        camera: cam(),
        has_prior_focal_length: true,
    });
    g.camera2 = Some(DbCamera {
        camera_id: 2,
        camera: Camera::default_guess(CameraModelId::SimpleRadial, 640, 480),
        has_prior_focal_length: false,
    });
    g
}

#[test]
fn everything_round_trips() {
    let (_d, p) = tmp();
    let mut db = Database::create(&p).unwrap();
    assert_eq!(db.schema().layout, SchemaLayout::Colmap4);
    assert_eq!(db.schema().user_version, COLMAP_USER_VERSION);
    let kp = Keypoints::new(4, vec![10.5, 20.5, 2.0, 0.3, 1.5, 2.5, 1.0, -0.1]).unwrap();
    let desc = Descriptors::from_f32(
        DescriptorType::AlikedN32,
        3,
        &[0.1, 0.2, 0.3, -1.0, 0.0, 2.0],
    )
    .unwrap();
    let g = full_geometry();
    let (c1, i1, i2, i3) = db
        .write(|w| {
            let c1 = w.add_camera(&cam(), true)?;
            let c2 = w.add_camera(
                &Camera::default_guess(CameraModelId::SimpleRadial, 640, 480),
                false,
            )?;
            let i1 = w.add_image("a.png", c1)?;
            let i2 = w.add_image("b.png", c2)?;
            let i3 = w.add_image_with_id(10, "c.png", c1)?;
            w.write_keypoints(i1, &kp)?;
            w.write_descriptors(i1, &desc)?;
            w.write_matches(i2, i1, &[[7, 0], [8, 1]])?;
            w.write_two_view_geometry(i1, i2, &g)?;
            w.write_two_view_geometry(i3, i2, &g)?;
            Ok((c1, i1, i2, i3))
        })
        .unwrap();
    assert_eq!((c1, i1, i2, i3), (1, 1, 2, 10));
    let cams = db.cameras().unwrap();
    assert_eq!(cams.len(), 2);
    assert_eq!(cams[0].camera, cam());
    assert!(cams[0].has_prior_focal_length && !cams[1].has_prior_focal_length);
    assert_eq!(
        db.images().unwrap()[2],
        DbImage {
            image_id: 10,
            name: "c.png".into(),
            camera_id: 1
        }
    );
    assert_eq!(db.keypoints(i1).unwrap().unwrap(), kp);
    assert_eq!(db.keypoints(i2).unwrap(), None);
    assert_eq!(db.descriptors(i1).unwrap().unwrap(), desc);
    assert_eq!(db.matches(i2, i1).unwrap().unwrap(), vec![[7, 0], [8, 1]]);
    assert_eq!(db.matches(i1, i2).unwrap().unwrap(), vec![[0, 7], [1, 8]]);
    assert_eq!(
        db.all_matches().unwrap(),
        vec![((1, 2), vec![[0, 7], [1, 8]])]
    );
    let back = db.two_view_geometry(i1, i2).unwrap().unwrap();
    assert_eq!(back.inlier_matches, g.inlier_matches);
    assert_eq!(back.f, g.f);
    assert_eq!(back.camera1, g.camera1);
    assert!(
        (back.cam2_from_cam1.unwrap().translation - g.cam2_from_cam1.unwrap().translation).norm()
            < 1e-15
    );
    // Written as (10, 2): stored inverted under pair (2, 10), read back in the caller's order.
    let back = db.two_view_geometry(i3, i2).unwrap().unwrap();
    assert_eq!(back.inlier_matches, g.inlier_matches);
    assert_eq!(back.f, g.f);
    assert_eq!(back.camera2, g.camera2);
    let h = back.h.unwrap();
    assert!((h - g.h.unwrap()).abs().max() < 1e-12);
    let rev = db.two_view_geometry(i2, i3).unwrap().unwrap();
    assert_eq!(rev.f, g.f.map(|f| f.transpose()));
    assert_eq!(rev.inlier_matches, vec![[1, 0], [3, 2], [4, 5]]);
    assert_eq!(
        db.rig_frame_state().unwrap(),
        RigFrameState::CompleteTrivial
    );
    let s = db.stats().unwrap();
    assert_eq!(
        (s.num_cameras, s.num_images, s.num_rigs, s.num_frames),
        (2, 3, Some(2), Some(3))
    );
    assert_eq!(s.keypoints.total, 2);
    assert_eq!(
        s.camera_models.into_iter().collect::<Vec<_>>(),
        [
            ("OPENCV_FISHEYE".to_string(), 1),
            ("SIMPLE_RADIAL".to_string(), 1)
        ]
    );
    assert_eq!(s.keypoint_widths[&4], 1);
    assert_eq!(s.descriptor_formats[&(DescriptorType::AlikedN32, 12)], 1);
    assert_eq!(s.inliers.total, 6);
    assert_eq!(s.two_view_configs[&TwoViewConfig::Calibrated], 2);
}

#[test]
fn failed_batch_leaves_the_previous_state() {
    let (_d, p) = tmp();
    let mut db = Database::create(&p).unwrap();
    db.write(|w| {
        let c = w.add_camera(&cam(), false)?;
        w.add_image("a.png", c)?;
        Ok(())
    })
    .unwrap();
    let err = db
        .write(|w| {
            w.add_image("b.png", 1)?;
            w.write_keypoints(2, &Keypoints::from_xy(&[[1.0, 2.0]]))?;
            w.add_image("a.png", 1)?; // duplicate name: UNIQUE constraint
            Ok(())
        })
        .unwrap_err();
    assert!(matches!(err, Error::Sqlite { .. }), "{err}");
    assert_eq!(db.images().unwrap().len(), 1);
    assert_eq!(db.keypoints(2).unwrap(), None);
    drop(db);
    // The closed file is complete without its WAL.
    assert!(!p.with_extension("db-wal").exists());
    let db = Database::open_read_only(&p).unwrap();
    assert_eq!(db.images().unwrap().len(), 1);
}

#[test]
fn bad_keypoint_blob_names_record_and_offset() {
    let (_d, p) = tmp();
    let mut db = Database::create(&p).unwrap();
    db.write(|w| {
        let c = w.add_camera(&cam(), false)?;
        w.add_image("a.png", c)?;
        Ok(())
    })
    .unwrap();
    db.conn
        .execute(
            "INSERT INTO keypoints VALUES (1, 3, 2, ?1)",
            [vec![0u8; 20]],
        )
        .unwrap();
    let e = db.keypoints(1).unwrap_err().to_string();
    assert!(
        e.contains("database.db")
            && e.contains("image_id 1")
            && e.contains("byte offset 20")
            && e.contains("24"),
        "{e}"
    );
    db.conn
        .execute("UPDATE keypoints SET cols = 3, data = ?1", [vec![0u8; 36]])
        .unwrap();
    assert!(db
        .keypoints(1)
        .unwrap_err()
        .to_string()
        .contains("2, 4 or 6"));
    db.conn
        .execute(
            "INSERT INTO matches VALUES (?1, 2, 2, ?2)",
            params![pair_id(1, 2), vec![0u8; 15]],
        )
        .unwrap();
    let e = db.matches(1, 2).unwrap_err().to_string();
    assert!(
        e.contains("pair_id 2147483649") && e.contains("byte offset 15"),
        "{e}"
    );
    db.conn
        .execute("UPDATE cameras SET params = ?1", [vec![0u8; 12]])
        .unwrap();
    let e = db.cameras().unwrap_err().to_string();
    assert!(
        e.contains("camera_id 1") && e.contains("byte offset 12"),
        "{e}"
    );
}

#[test]
fn non_colmap_files_are_rejected() {
    let (d, p) = tmp();
    let c = Connection::open(&p).unwrap();
    c.execute_batch("CREATE TABLE cameras (x INTEGER); CREATE TABLE stuff (y)")
        .unwrap();
    drop(c);
    let e = Database::open(&p).unwrap_err();
    assert!(matches!(e, Error::NotColmapDatabase { .. }), "{e}");
    assert!(e.to_string().contains("images"), "{e}");
    let text = d.path().join("notes.db");
    std::fs::write(
        &text,
        "this is not sqlite at all, just some text that is long enough to be a header......",
    )
    .unwrap();
    let e = Database::open_read_only(&text).unwrap_err();
    assert!(matches!(e, Error::NotColmapDatabase { .. }), "{e}");
    let e = Database::open_read_only(d.path().join("missing.db")).unwrap_err();
    assert!(
        matches!(e, Error::Io { .. }) && e.to_string().contains("missing.db"),
        "{e}"
    );
}

/// The COLMAP 3.8 schema (images with prior pose columns, descriptors without `type`).
const COLMAP38: &str = "
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL, prior_qw REAL, prior_qx REAL, prior_qy REAL, prior_qz REAL, prior_tx REAL, prior_ty REAL, prior_tz REAL, CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647), FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE UNIQUE INDEX index_name ON images(name);
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB);
";

#[test]
fn reads_colmap_38_databases() {
    let (_d, p) = tmp();
    let c = Connection::open(&p).unwrap();
    c.execute_batch(COLMAP38).unwrap();
    let params_blob = f64_blob(&[500.0, 320.0, 240.0, 0.01]);
    c.execute(
        "INSERT INTO cameras VALUES (1, 2, 640, 480, ?1, 0)",
        [params_blob],
    )
    .unwrap();
    c.execute(
        "INSERT INTO images VALUES (1, 'a.jpg', 1, 1, 0, 0, 0, NULL, NULL, NULL)",
        [],
    )
    .unwrap();
    c.execute(
        "INSERT INTO images VALUES (2, 'b.jpg', 1, NULL, NULL, NULL, NULL, NULL, NULL, NULL)",
        [],
    )
    .unwrap();
    c.execute(
        "INSERT INTO keypoints VALUES (1, 1, 6, ?1)",
        [f32_blob(&[1.5, 2.5, 1.0, 0.0, 0.0, 1.0])],
    )
    .unwrap();
    c.execute(
        "INSERT INTO descriptors VALUES (1, 1, 128, ?1)",
        [vec![7u8; 128]],
    )
    .unwrap();
    c.execute(
        "INSERT INTO matches VALUES (?1, 1, 2, ?2)",
        params![pair_id(1, 2), u32_pairs_blob(&[[0, 3]])],
    )
    .unwrap();
    c.execute(
        "INSERT INTO two_view_geometries VALUES (?1, 1, 2, ?2, 3, ?3, NULL, NULL, ?4, ?5)",
        params![
            pair_id(1, 2),
            u32_pairs_blob(&[[0, 3]]),
            mat3_blob(&Matrix3::identity()),
            f64_blob(&[1.0, 0.0, 0.0, 0.0]),
            f64_blob(&[0.0, 0.0, 0.0])
        ],
    )
    .unwrap();
    drop(c);
    let mut db = Database::open(&p).unwrap();
    assert_eq!(db.schema().layout, SchemaLayout::Colmap3);
    assert!(db.schema().has_image_priors && !db.schema().has_descriptor_type);
    assert!(db.schema().to_string().contains("3.x"));
    assert_eq!(
        db.cameras().unwrap()[0].camera.params,
        vec![500.0, 320.0, 240.0, 0.01]
    );
    assert_eq!(db.images().unwrap().len(), 2);
    assert_eq!(db.keypoints(1).unwrap().unwrap().cols(), 6);
    let d = db.descriptors(1).unwrap().unwrap();
    assert_eq!(
        (d.kind, d.cols(), d.bytes()[0]),
        (DescriptorType::Undefined, 128, 7)
    );
    assert_eq!(db.matches(2, 1).unwrap().unwrap(), vec![[3, 0]]);
    let g = db.two_view_geometry(1, 2).unwrap().unwrap();
    assert_eq!(
        (g.config, g.f, g.e, g.camera1.is_none()),
        (
            TwoViewConfig::Uncalibrated,
            Some(Matrix3::identity()),
            None,
            true
        )
    );
    assert_eq!(db.rig_frame_state().unwrap(), RigFrameState::Absent);
    assert!(db.stats().unwrap().num_rigs.is_none());
    assert!(matches!(db.write(|_| Ok(())), Err(Error::Invalid(_))));
}

#[test]
fn rig_frame_sets_stay_complete() {
    let (_d, p) = tmp();
    let mut db = Database::create(&p).unwrap();
    db.write(|w| {
        let c = w.add_camera(&cam(), false)?;
        let c2 = w.add_camera(&cam(), false)?;
        for i in 0..4 {
            w.add_image(&format!("{i}.png"), if i % 2 == 0 { c } else { c2 })?;
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(
        db.rig_frame_state().unwrap(),
        RigFrameState::CompleteTrivial
    );
    assert_eq!(db.stats().unwrap().num_rigs, Some(2));
    db.conn
        .execute("DELETE FROM frame_data WHERE data_id = 3", [])
        .unwrap();
    assert_eq!(db.rig_frame_state().unwrap(), RigFrameState::Partial);
    db.write(|w| w.write_trivial_rigs_and_frames()).unwrap();
    assert_eq!(
        db.rig_frame_state().unwrap(),
        RigFrameState::CompleteTrivial
    );
    // A database whose images have no frames (legacy "none") stays without frames.
    db.conn
        .execute_batch("DELETE FROM frame_data; DELETE FROM frames; DELETE FROM rigs")
        .unwrap();
    db.write(|w| w.add_image("new.png", 1).map(|_| ())).unwrap();
    assert_eq!(db.rig_frame_state().unwrap(), RigFrameState::Empty);
}

#[test]
fn schema_columns_are_in_colmap_order() {
    let (_d, p) = tmp();
    let db = Database::create(&p).unwrap();
    let cols = |t: &str| table_columns(&db.conn, &p, t).unwrap().join(",");
    assert_eq!(
        cols("cameras"),
        "camera_id,model,width,height,params,prior_focal_length"
    );
    assert_eq!(cols("images"), "image_id,name,camera_id");
    assert_eq!(cols("descriptors"), "image_id,type,rows,cols,data");
    assert_eq!(
        cols("two_view_geometries"),
        "pair_id,rows,cols,data,config,F,E,H,qvec,tvec,camera1,camera2"
    );
    assert_eq!(
        cols("rig_sensors"),
        "rig_id,sensor_id,sensor_type,sensor_from_rig"
    );
    assert_eq!(cols("frame_data"), "frame_id,data_id,sensor_id,sensor_type");
    assert_eq!(cols("pose_priors"), "pose_prior_id,corr_data_id,corr_sensor_id,corr_sensor_type,position,position_covariance,gravity,coordinate_system");
}

#[test]
fn fuzz_entry_point_reports_errors_without_panicking() {
    // Valid: 2-column keypoints of 1 row (8 bytes), matches of 1 row.
    let mut ok = vec![8 + 2, 8 + 1, 8 + 2, 8, 8 + 8, 8 + 1, 8 + 2, 8 + 3];
    ok.extend_from_slice(&[0u8; 8]);
    assert!(
        fuzz_read_raw_rows(&ok).is_err(),
        "the 8-byte camera params blob is too short for SIMPLE_RADIAL"
    );
    for seed in 0u8..=255 {
        let data: Vec<u8> = (0..seed as usize)
            .map(|i| (i as u8).wrapping_mul(seed).wrapping_add(7))
            .collect();
        let _ = fuzz_read_raw_rows(&data);
    }
}

/// Child half of `a_crash_mid_batch_keeps_the_last_commit`: commits one image, then dies
/// (abort, no unwinding, no destructors) in the middle of a second batch.
#[test]
fn crash_child() {
    let Some(p) = std::env::var_os("ENDOSFM_DB_CRASH_CHILD") else {
        return;
    };
    let mut db = Database::create(PathBuf::from(p)).unwrap();
    db.write(|w| {
        let c = w.add_camera(&cam(), false)?;
        w.add_image("kept.png", c)?;
        Ok(())
    })
    .unwrap();
    let _ = db.write(|w| -> Result<()> {
        for i in 0..100 {
            let id = w.add_image(&format!("lost{i}.png"), 1)?;
            w.write_keypoints(id, &Keypoints::from_xy(&[[1.0, 2.0]; 500]))?;
        }
        std::process::abort();
    });
}

#[test]
fn a_crash_mid_batch_keeps_the_last_commit() {
    let (_d, p) = tmp();
    let status = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "database::tests::crash_child",
            "--nocapture",
            "--test-threads=1",
        ])
        .env("ENDOSFM_DB_CRASH_CHILD", &p)
        .status()
        .unwrap();
    assert!(!status.success(), "the child must have aborted");
    // The WAL left behind by the dead process is recovered by SQLite on open.
    let db = Database::open_read_only(&p).unwrap();
    let images = db.images().unwrap();
    assert_eq!(images.len(), 1);
    assert_eq!(images[0].name, "kept.png");
    assert_eq!(db.stats().unwrap().keypoints.count, 0);
    assert_eq!(
        db.rig_frame_state().unwrap(),
        RigFrameState::CompleteTrivial
    );
}

#[test]
fn databases_from_before_4_2_have_no_camera_blobs() {
    let (_d, p) = tmp();
    drop(Database::create(&p).unwrap());
    let c = Connection::open(&p).unwrap();
    c.execute_batch("ALTER TABLE two_view_geometries DROP COLUMN camera1; ALTER TABLE two_view_geometries DROP COLUMN camera2; PRAGMA user_version = 0").unwrap();
    drop(c);
    let mut db = Database::open(&p).unwrap();
    assert!(!db.schema().has_two_view_cameras);
    assert!(
        db.schema().to_string().contains("before 4.2"),
        "{}",
        db.schema()
    );
    db.write(|w| {
        let c = w.add_camera(&cam(), false)?;
        w.add_image("a", c)?;
        w.add_image("b", c)?;
        w.write_two_view_geometry(2, 1, &full_geometry())
    })
    .unwrap();
    let g = db.two_view_geometry(2, 1).unwrap().unwrap();
    assert_eq!(
        (g.inlier_matches, g.f, g.camera1),
        (full_geometry().inlier_matches, full_geometry().f, None)
    );
}

#[test]
fn refinement_keeps_the_detections_and_undoing_it_restores_them() {
    let (_d, path) = tmp();
    let mut db = Database::create(&path).unwrap();
    let detected = Keypoints::from_xy(&[[1.0, 2.0], [3.0, 4.0]]);
    let refined = Keypoints::from_xy(&[[1.25, 2.0], [3.0, 3.5]]);
    let verified = TwoViewGeometry::new(TwoViewConfig::Calibrated, vec![[0, 0], [1, 1]]);
    let filtered = TwoViewGeometry::new(TwoViewConfig::Calibrated, vec![[1, 1]]);
    db.write(|w| {
        let c = w.add_camera(&cam(), true)?;
        for name in ["a", "b"] {
            let id = w.add_image(name, c)?;
            w.write_keypoints(id, &detected)?;
        }
        w.write_two_view_geometry(1, 2, &verified)
    })
    .unwrap();
    assert_eq!(db.refined_images().unwrap(), 0);
    // Refined twice: the kept detection is the first one, never a refined position.
    for _ in 0..2 {
        db.write(|w| {
            w.write_refined_keypoints(1, &refined)?;
            w.write_filtered_two_view_geometry(2, 1, &filtered.inverted())
        })
        .unwrap();
    }
    assert_eq!(db.keypoints(1).unwrap().unwrap(), refined);
    assert_eq!(
        db.two_view_geometry(1, 2).unwrap().unwrap().inlier_matches,
        vec![[1, 1]]
    );
    assert_eq!(db.refined_images().unwrap(), 1);
    let restored = db.write(|w| w.undo_refinement()).unwrap();
    assert_eq!(restored, (1, 1));
    assert_eq!(db.keypoints(1).unwrap().unwrap(), detected);
    assert_eq!(db.two_view_geometry(1, 2).unwrap().unwrap(), verified);
    assert_eq!(db.refined_images().unwrap(), 0);
    assert_eq!(db.write(|w| w.undo_refinement()).unwrap(), (0, 0));

    // New detections or new verification replace what refinement kept.
    db.write(|w| w.write_refined_keypoints(2, &refined))
        .unwrap();
    db.write(|w| w.write_keypoints(2, &detected)).unwrap();
    assert_eq!(db.refined_images().unwrap(), 0);
    db.write(|w| {
        w.write_filtered_two_view_geometry(1, 2, &filtered)?;
        w.clear_matches()
    })
    .unwrap();
    assert_eq!(db.write(|w| w.undo_refinement()).unwrap(), (0, 0));
    assert!(db.two_view_geometry(1, 2).unwrap().is_none());
}
