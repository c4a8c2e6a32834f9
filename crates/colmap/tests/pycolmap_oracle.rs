//! Oracle tests against pycolmap 4.2.1 and plyfile (tests/python/colmap_oracle.py): databases and
//! models written by endosfm are read identically by pycolmap (and mapped by it), and what
//! pycolmap writes is read identically by endosfm. Skipped (with a message) when the Python venv
//! is missing, unless ENDOSFM_REQUIRE_ORACLES=1.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use serde_json::Value;

use endosfm_colmap::ply::{write_ply, PlyEncoding, PlyPrecision, PlyWriteOptions, PointCloud};
use endosfm_colmap::{
    Database, DbCamera, DescriptorType, Descriptors, Image, Keypoints, Point2D, Reconstruction,
    TrackElement, TwoViewConfig, TwoViewGeometry,
};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join(".endosfm/venv/bin/python"));
    if p.exists() {
        return Some(p);
    }
    if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
        panic!("ENDOSFM_REQUIRE_ORACLES=1 but the oracle Python {} does not exist (run scripts/setup.sh --test)", p.display());
    }
    eprintln!(
        "skipped: no oracle Python at {} (set ENDOSFM_PYTHON or run scripts/setup.sh --test)",
        p.display()
    );
    None
}

fn oracle(py: &Path, args: &[&dyn AsRef<std::ffi::OsStr>]) -> String {
    let mut cmd = Command::new(py);
    cmd.arg(workspace().join("tests/python/colmap_oracle.py"));
    for a in args {
        cmd.arg(a);
    }
    let out = cmd.output().expect("run the oracle");
    assert!(
        out.status.success(),
        "oracle {:?} failed:\n{}\n{}",
        args.iter()
            .map(|a| a.as_ref().to_string_lossy().to_string())
            .collect::<Vec<_>>(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not an integer: {v}"))
}

fn mat_json(v: &Value) -> Option<Matrix3<f64>> {
    v.as_array()
        .map(|rows| Matrix3::from_fn(|r, c| f(&rows[r][c])))
}

fn pairs_json(v: &Value) -> Vec<[u32; 2]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|m| [u(&m[0]) as u32, u(&m[1]) as u32])
        .collect()
}

fn camera_json(v: &Value) -> Option<DbCamera> {
    if v.is_null() {
        return None;
    }
    let model = CameraModelId::from_id(u(&v["model"]) as i32).unwrap();
    let params = v["params"].as_array().unwrap().iter().map(f).collect();
    Some(DbCamera {
        camera_id: u(&v["camera_id"]) as u32,
        camera: Camera::new(model, u(&v["width"]), u(&v["height"]), params).unwrap(),
        has_prior_focal_length: v["prior"].as_bool().unwrap(),
    })
}

fn pose_json(v: &Value) -> Option<([f64; 4], [f64; 3])> {
    if v.is_null() {
        return None;
    }
    let q = v["qvec"].as_array().unwrap();
    let t = v["tvec"].as_array().unwrap();
    Some((
        [f(&q[0]), f(&q[1]), f(&q[2]), f(&q[3])],
        [f(&t[0]), f(&t[1]), f(&t[2])],
    ))
}

/// Compares everything pycolmap read (dump-db JSON) with what endosfm reads from the same file.
fn assert_db_matches_json(db: &Database, j: &Value) {
    let cams = db.cameras().unwrap();
    let jc = j["cameras"].as_array().unwrap();
    assert_eq!(cams.len(), jc.len());
    for (c, v) in cams.iter().zip(jc) {
        assert_eq!(Some(c.clone()), camera_json(v));
    }
    let images = db.images().unwrap();
    let ji = j["images"].as_array().unwrap();
    assert_eq!(images.len(), ji.len());
    for (i, v) in images.iter().zip(ji) {
        assert_eq!(
            (i.image_id as u64, i.name.as_str(), i.camera_id as u64),
            (
                u(&v["image_id"]),
                v["name"].as_str().unwrap(),
                u(&v["camera_id"])
            )
        );
    }
    let s = db.stats().unwrap();
    assert_eq!(
        (s.num_rigs, s.num_frames),
        (Some(u(&j["num_rigs"])), Some(u(&j["num_frames"])))
    );
    for i in &images {
        let k = db.keypoints(i.image_id).unwrap();
        let jk = &j["keypoints"][i.image_id.to_string()];
        match k {
            None => assert!(jk.is_null()),
            Some(k) => {
                assert_eq!(k.cols() as u64, u(&jk["cols"]));
                let data: Vec<f32> = jk["data"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| f(v) as f32)
                    .collect();
                assert_eq!(k.data(), &data[..], "keypoints of image {}", i.image_id);
            }
        }
        let d = db.descriptors(i.image_id).unwrap();
        let jd = &j["descriptors"][i.image_id.to_string()];
        match d {
            None => assert!(jd.is_null()),
            Some(d) => {
                assert_eq!(d.kind.id(), jd["type"].as_i64().unwrap());
                assert_eq!(d.rows() as u64, u(&jd["rows"]));
                let hex: String = d.bytes().iter().map(|b| format!("{b:02x}")).collect();
                assert_eq!(
                    hex,
                    jd["hex"].as_str().unwrap(),
                    "descriptors of image {}",
                    i.image_id
                );
                // pycolmap's descriptor matrix is cols wide in its own dtype (uint8 or float32).
                let width = if jd["dtype"] == "float32" {
                    4 * u(&jd["cols"])
                } else {
                    u(&jd["cols"])
                };
                assert_eq!(d.cols() as u64, width);
            }
        }
    }
    let jm = j["matches"].as_array().unwrap();
    assert_eq!(
        jm.len(),
        2 * db.all_matches().unwrap().len(),
        "pycolmap reads each pair in both orders"
    );
    for m in jm {
        let (a, b) = (u(&m["pair"][0]) as u32, u(&m["pair"][1]) as u32);
        assert_eq!(
            db.matches(a, b).unwrap().unwrap(),
            pairs_json(&m["matches"]),
            "matches {a}-{b}"
        );
    }
    let jg = j["two_view_geometries"].as_array().unwrap();
    assert_eq!(jg.len(), 2 * db.all_two_view_geometries().unwrap().len());
    for g in jg {
        let (a, b) = (u(&g["pair"][0]) as u32, u(&g["pair"][1]) as u32);
        let ours = db.two_view_geometry(a, b).unwrap().unwrap();
        let v = &g["geometry"];
        assert_eq!(ours.config.id(), v["config"].as_i64().unwrap());
        assert_eq!(
            ours.inlier_matches,
            pairs_json(&v["inliers"]),
            "inliers {a}-{b}"
        );
        assert_eq!(ours.f, mat_json(&v["F"]), "F {a}-{b}");
        assert_eq!(ours.e, mat_json(&v["E"]), "E {a}-{b}");
        // H^-1 is computed (COLMAP: Eigen inverse, ours: nalgebra): equal to rounding.
        match (ours.h, mat_json(&v["H"])) {
            (Some(h), Some(jh)) => {
                assert!((h - jh).abs().max() <= 1e-12 * jh.abs().max(), "H {a}-{b}")
            }
            (x, y) => assert_eq!(x, y),
        }
        match (ours.cam2_from_cam1, pose_json(&v["pose"])) {
            // COLMAP normalises the stored quaternion on read (last-digit changes); translations are exact.
            (Some(p), Some((q, t))) if a < b => {
                let dq = p
                    .qvec_wxyz()
                    .iter()
                    .zip(q)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max);
                assert!(
                    dq < 1e-15 && p.tvec() == t,
                    "pose {a}-{b}: {:?} vs {q:?}",
                    p.qvec_wxyz()
                );
            }
            (Some(p), Some((q, t))) => {
                let jp = Rigid3::from_colmap(q, t);
                assert!(
                    p.rotation.angle_to(&jp.rotation) < 1e-14
                        && (p.translation - jp.translation).norm() < 1e-12,
                    "pose {a}-{b}"
                );
            }
            (x, y) => assert_eq!(x.is_none(), y.is_none(), "pose presence {a}-{b}"),
        }
        assert_eq!(ours.camera1, camera_json(&v["camera1"]), "camera1 {a}-{b}");
        assert_eq!(ours.camera2, camera_json(&v["camera2"]), "camera2 {a}-{b}");
    }
}

fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

/// A small scene with exact geometry: 10 images along a gently curving path, 400 points.
fn write_synthetic_db(path: &Path) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let cam = Camera::new(
        CameraModelId::Pinhole,
        640,
        480,
        vec![500.0, 505.0, 320.0, 240.0],
    )
    .unwrap();
    let points: Vec<Vector3<f64>> = (0..400)
        .map(|_| {
            Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(5.0..9.0),
            )
        })
        .collect();
    let poses: Vec<Rigid3> = (0..10)
        .map(|i| {
            let x = -1.5 + i as f64 / 3.0;
            let rot = UnitQuaternion::from_euler_angles(0.01 * i as f64, -0.04 * x, 0.02);
            // cam_from_world with centre (x, 0.1 x^2, 0): t = -R c.
            let c = Vector3::new(x, 0.1 * x * x, 0.0);
            Rigid3::new(rot, -(rot * c))
        })
        .collect();
    // Per image: keypoints in a shuffled order, remembering which point each one shows.
    let mut feature_of: Vec<Vec<Option<u32>>> = Vec::new();
    let mut keypoints = Vec::new();
    for pose in &poses {
        let mut obs: Vec<(usize, [f32; 2])> = Vec::new();
        for (pi, x) in points.iter().enumerate() {
            if let Some(uv) = cam.project(&pose.transform_point(x)) {
                if uv.x > 0.0 && uv.y > 0.0 && uv.x < 640.0 && uv.y < 480.0 {
                    obs.push((
                        pi,
                        [
                            uv.x as f32 + rng.random_range(-0.2..0.2),
                            uv.y as f32 + rng.random_range(-0.2..0.2),
                        ],
                    ));
                }
            }
        }
        for k in (1..obs.len()).rev() {
            obs.swap(k, rng.random_range(0..=k));
        }
        let mut map = vec![None; points.len()];
        let mut data = Vec::new();
        for (idx, (pi, xy)) in obs.iter().enumerate() {
            map[*pi] = Some(idx as u32);
            data.extend_from_slice(&[xy[0], xy[1], 1.5, 0.25]);
        }
        feature_of.push(map);
        keypoints.push(Keypoints::new(4, data).unwrap());
    }
    let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 505.0, 240.0, 0.0, 0.0, 1.0);
    let kinv = k.try_inverse().unwrap();
    let mut db = Database::create(path).unwrap();
    db.write(|w| {
        let c = w.add_camera(&cam, true)?;
        for (i, kp) in keypoints.iter().enumerate() {
            let id = w.add_image(&format!("frame_{i:04}.png"), c)?;
            w.write_keypoints(id, kp)?;
            let desc: Vec<f32> = (0..kp.len() * 8).map(|v| (v as f32 * 0.37).sin()).collect();
            w.write_descriptors(
                id,
                &Descriptors::from_f32(DescriptorType::AlikedN32, 8, &desc)?,
            )?;
        }
        for a in 0..poses.len() {
            for b in a + 1..poses.len().min(a + 5) {
                let m: Vec<[u32; 2]> = (0..points.len())
                    .filter_map(|p| Some([feature_of[a][p]?, feature_of[b][p]?]))
                    .collect();
                // Written in both orientations across pairs to exercise pair_id ordering.
                let (ia, ib) = (a as u32 + 1, b as u32 + 1);
                let rel = poses[b].compose(&poses[a].inverse());
                let e = skew(&rel.translation) * rel.rotation.to_rotation_matrix().into_inner();
                let mut g = TwoViewGeometry::new(TwoViewConfig::Calibrated, m.clone());
                g.e = Some(e);
                g.f = Some(kinv.transpose() * e * kinv);
                g.cam2_from_cam1 = Some(rel);
                g.camera1 = Some(DbCamera {
                    camera_id: c,
                    camera: cam.clone(),
                    has_prior_focal_length: true,
                });
                g.camera2 = g.camera1.clone();
                if b % 2 == 0 {
                    w.write_matches(ia, ib, &m)?;
                    w.write_two_view_geometry(ia, ib, &g)?;
                } else {
                    let swapped: Vec<[u32; 2]> = m.iter().map(|p| [p[1], p[0]]).collect();
                    w.write_matches(ib, ia, &swapped)?;
                    w.write_two_view_geometry(ib, ia, &g.inverted())?;
                }
            }
        }
        Ok(())
    })
    .unwrap();
}

#[test]
fn endosfm_database_is_read_identically_and_mapped_by_pycolmap() {
    let Some(py) = python() else { return };
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("database.db");
    write_synthetic_db(&path);
    let copy = d.path().join("copy.db");
    std::fs::copy(&path, &copy).unwrap();
    let out = d.path().join("dump.json");
    oracle_cmd(&py, "dump-db", &[&copy, &out]);
    let db = Database::open_read_only(&path).unwrap();
    assert_db_matches_json(&db, &json(&out));
    drop(db);

    let mapped = d.path().join("mapped.db");
    std::fs::copy(&path, &mapped).unwrap();
    let images = d.path().join("images");
    let sparse = d.path().join("sparse");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::create_dir_all(&sparse).unwrap();
    let summary: Value =
        serde_json::from_str(oracle(&py, &[&"map", &mapped, &images, &sparse]).trim()).unwrap();
    let models = summary.as_array().unwrap();
    assert!(!models.is_empty(), "pycolmap built no model");
    assert_eq!(u(&models[0]["registered"]), 10, "{summary}");
    assert!(u(&models[0]["points"]) > 300, "{summary}");
    assert!(f(&models[0]["mean_reprojection_error"]) < 0.5, "{summary}");
    // And endosfm reads the model pycolmap wrote.
    let rec = Reconstruction::read(sparse.join("0")).unwrap();
    assert_eq!(rec.num_registered_images(), 10);
    rec.validate().unwrap();
}

// `oracle` takes the subcommand as its first argument.
fn oracle_cmd(py: &Path, cmd: &str, args: &[&Path]) -> String {
    let mut all: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![&cmd];
    for a in args {
        all.push(a);
    }
    oracle(py, &all)
}

#[test]
fn pycolmap_database_is_read_identically() {
    let Some(py) = python() else { return };
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("synth.db");
    let out = d.path().join("dump.json");
    oracle_cmd(&py, "synth-db", &[&path, &out]);
    let db = Database::open_read_only(&path).unwrap();
    assert_eq!(db.schema().user_version, 4_020_100);
    assert_eq!(
        db.rig_frame_state().unwrap(),
        endosfm_colmap::RigFrameState::CompleteTrivial
    );
    let j = json(&out);
    assert!(!j["two_view_geometries"].as_array().unwrap().is_empty());
    assert_db_matches_json(&db, &j);
}

#[test]
fn pycolmap_model_round_trips_through_endosfm() {
    let Some(py) = python() else { return };
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    oracle_cmd(&py, "synth-model", &[p]);
    let from_bin = Reconstruction::read_binary(p.join("bin")).unwrap();
    let from_txt = Reconstruction::read_text(p.join("txt")).unwrap();
    assert_eq!(from_bin.rigs.len(), 1);
    assert_eq!(
        from_bin.rigs.values().next().unwrap().sensors.len(),
        1,
        "a two-camera rig"
    );
    from_bin.write_binary(p.join("rb")).unwrap();
    from_bin.write_text(p.join("rt")).unwrap();
    from_txt.write_binary(p.join("tb")).unwrap();
    for other in ["rb", "rt", "tb"] {
        oracle_cmd(&py, "compare-models", &[&p.join("bin"), &p.join(other)]);
    }
    // Byte-identical except frames (whose poses endosfm re-derives from the images).
    for f in ["cameras.bin", "images.bin", "points3D.bin", "rigs.bin"] {
        assert_eq!(
            std::fs::read(p.join("bin").join(f)).unwrap(),
            std::fs::read(p.join("rb").join(f)).unwrap(),
            "{f}"
        );
    }
    for f in ["cameras.txt", "images.txt", "points3D.txt", "rigs.txt"] {
        assert_eq!(
            std::fs::read_to_string(p.join("txt").join(f)).unwrap(),
            std::fs::read_to_string(p.join("rt").join(f)).unwrap(),
            "{f}"
        );
    }
}

fn te(image_id: u32, point2d_idx: u32) -> TrackElement {
    TrackElement {
        image_id,
        point2d_idx,
    }
}

#[test]
fn endosfm_model_is_read_identically_by_pycolmap() {
    let Some(py) = python() else { return };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut rec = Reconstruction::new();
    rec.add_camera(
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
    rec.add_camera(
        2,
        Camera::new(
            CameraModelId::SimpleRadial,
            640,
            480,
            vec![500.0, 320.0, 240.0, -0.01],
        )
        .unwrap(),
    );
    for id in 1..=6u32 {
        let pts = (0..50)
            .map(|_| Point2D::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)))
            .collect();
        rec.add_image(Image::new(
            id,
            1 + id % 2,
            format!("seq/frame_{id}.jpg"),
            pts,
        ))
        .unwrap();
        if id != 4 {
            let q = UnitQuaternion::from_euler_angles(rng.random(), rng.random(), rng.random());
            rec.register_image(
                id,
                Rigid3::new(q, Vector3::new(rng.random(), rng.random(), rng.random())),
            )
            .unwrap();
        }
    }
    for k in 0..40u32 {
        let track = vec![te(1, k), te(2, k), te(3 + k % 2, 49 - k)];
        let xyz = Vector3::new(rng.random(), rng.random(), rng.random::<f64>() * 1e3);
        let id = rec
            .add_point3d(xyz, [k as u8, 255 - k as u8, 7], track)
            .unwrap();
        *rec.points3d_mut().find(|(i, ..)| *i == id).unwrap().3 = k as f64 / 7.0;
    }
    rec.deregister_image(4).unwrap();
    let d = tempfile::tempdir().unwrap();
    rec.write_binary(d.path().join("bin")).unwrap();
    rec.write_text(d.path().join("txt")).unwrap();
    oracle_cmd(
        &py,
        "compare-models",
        &[&d.path().join("bin"), &d.path().join("txt")],
    );
    let out = d.path().join("model.json");
    oracle_cmd(&py, "dump-model", &[&d.path().join("bin"), &out]);
    let j = json(&out);
    assert_eq!(u(&j["num_frames"]), 5);
    let ji = j["images"].as_object().unwrap();
    assert_eq!(ji.len(), rec.num_registered_images());
    for image in rec.images().values().filter(|i| i.is_registered()) {
        let v = &ji[&image.image_id.to_string()];
        assert_eq!(v["name"], image.name.as_str());
        assert_eq!(u(&v["camera_id"]), image.camera_id as u64);
        let (q, t) = pose_json(&v["pose"]).unwrap();
        let p = image.cam_from_world.unwrap();
        assert_eq!((p.qvec_wxyz(), p.tvec()), (q, t));
        let pts = v["points2D"].as_array().unwrap();
        for (p2, jp) in image.points2d.iter().zip(pts) {
            assert_eq!((p2.xy.x, p2.xy.y), (f(&jp[0]), f(&jp[1])));
            assert_eq!(
                p2.point3d_id.map_or(-1, |v| v as i64),
                jp[2].as_i64().unwrap()
            );
        }
    }
    let jp = j["points3D"].as_object().unwrap();
    assert_eq!(jp.len(), rec.points3d().len());
    for (id, p) in rec.points3d() {
        let v = &jp[&id.to_string()];
        let xyz: Vec<f64> = v["xyz"].as_array().unwrap().iter().map(f).collect();
        assert_eq!(xyz, vec![p.xyz.x, p.xyz.y, p.xyz.z]);
        assert_eq!(f(&v["error"]), p.error);
        let color: Vec<u64> = v["color"].as_array().unwrap().iter().map(u).collect();
        assert_eq!(color, p.color.iter().map(|&c| c as u64).collect::<Vec<_>>());
        let track: Vec<[u32; 2]> = pairs_json(&v["track"]);
        assert_eq!(
            track,
            p.track
                .iter()
                .map(|e| [e.image_id, e.point2d_idx])
                .collect::<Vec<_>>()
        );
    }
    for (id, c) in &rec.cameras {
        assert_eq!(
            camera_json(&j["cameras"][id.to_string()]).unwrap().camera,
            *c
        );
    }
}

#[test]
fn endosfm_ply_is_read_by_plyfile() {
    let Some(py) = python() else { return };
    let cloud = PointCloud {
        xyz: vec![
            [0.1, -2.5, 3.0],
            [1e-3, 4.0, -0.3],
            [12345.678, 0.0, 1.0 / 3.0],
        ],
        normals: Some(vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [1.0, 0.0, 0.0]]),
        colors: Some(vec![[255, 0, 1], [2, 128, 254], [9, 9, 9]]),
    };
    let d = tempfile::tempdir().unwrap();
    for (encoding, name) in [
        (PlyEncoding::BinaryLittleEndian, "binary_little_endian"),
        (PlyEncoding::Ascii, "ascii"),
    ] {
        for precision in [PlyPrecision::Float, PlyPrecision::Double] {
            let path = d.path().join(format!("{name}_{precision:?}.ply"));
            write_ply(
                &path,
                &cloud,
                PlyWriteOptions {
                    encoding,
                    precision,
                },
            )
            .unwrap();
            let out = d.path().join("ply.json");
            oracle_cmd(&py, "read-ply", &[&path, &out]);
            let j = json(&out);
            assert_eq!(j["format"], name);
            assert_eq!(u(&j["count"]), 3);
            let props: Vec<&str> = j["properties"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect();
            assert_eq!(
                props,
                ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
            );
            let xtype = j["types"][0].as_str().unwrap();
            assert_eq!(
                xtype,
                if precision == PlyPrecision::Float {
                    "float32"
                } else {
                    "float64"
                }
            );
            assert_eq!(j["types"][6], "uint8");
            for (i, p) in cloud.xyz.iter().enumerate() {
                for k in 0..3 {
                    let want = if precision == PlyPrecision::Float {
                        p[k] as f32 as f64
                    } else {
                        p[k]
                    };
                    assert_eq!(f(&j["xyz"][i][k]), want, "{name} {precision:?} point {i}");
                    assert_eq!(
                        f(&j["normals"][i][k]) as f32,
                        cloud.normals.as_ref().unwrap()[i][k]
                    );
                    assert_eq!(
                        u(&j["colors"][i][k]) as u8,
                        cloud.colors.as_ref().unwrap()[i][k]
                    );
                }
            }
        }
    }
}
