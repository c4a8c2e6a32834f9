//! Property tests: random models, point clouds and database contents round-trip exactly; random
//! corruption of binary models and PLY files gives errors, never panics.

use nalgebra::{UnitQuaternion, Vector3};
use proptest::prelude::*;

use endosfm_colmap::ply::{
    parse_ply, ply_bytes, PlyEncoding, PlyPrecision, PlyWriteOptions, PointCloud,
};
use endosfm_colmap::{
    BinaryModelBytes, Database, DescriptorType, Descriptors, Image, Keypoints, Point2D,
    Reconstruction, TrackElement, TwoViewConfig, TwoViewGeometry,
};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};

fn finite() -> impl Strategy<Value = f64> {
    prop_oneof![
        -1e6..1e6f64,
        -1.0..1.0f64,
        Just(0.0),
        Just(-0.0),
        Just(1e-300),
        Just(1.0 / 3.0)
    ]
}

prop_compose! {
    fn camera()(model in 0..CameraModelId::all().len(), w in 1u64..5000, h in 1u64..5000, seed in proptest::collection::vec(finite(), 16)) -> Camera {
        let m = CameraModelId::all()[model];
        Camera::new(m, w, h, seed[..m.num_params()].to_vec()).unwrap()
    }
}

prop_compose! {
    fn reconstruction()(
        cams in proptest::collection::vec(camera(), 1..4),
        images in proptest::collection::vec((proptest::collection::vec((finite(), finite()), 0..12), any::<bool>(), proptest::array::uniform4(-1.0..1.0f64), proptest::array::uniform3(finite())), 1..6),
        points in proptest::collection::vec((proptest::array::uniform3(finite()), any::<[u8; 3]>(), finite(), proptest::collection::vec((any::<u32>(), any::<u32>()), 1..5)), 0..20),
    ) -> Reconstruction {
        let mut r = Reconstruction::new();
        for (i, c) in cams.iter().enumerate() {
            r.add_camera(i as u32 + 1, c.clone());
        }
        let ncam = cams.len() as u32;
        for (i, (pts, reg, q, t)) in images.iter().enumerate() {
            let id = 2 * i as u32 + 1;
            let p2: Vec<Point2D> = pts.iter().map(|&(x, y)| Point2D::new(x, y)).collect();
            r.add_image(Image::new(id, id % ncam + 1, format!("img_{id}.png"), p2)).unwrap();
            if *reg || i == 0 {
                let quat = nalgebra::Quaternion::new(q[0] + 1.5, q[1], q[2], q[3]);
                r.register_image(id, Rigid3::new(UnitQuaternion::from_quaternion(quat), Vector3::from(*t))).unwrap();
            }
        }
        // Only registered images are written, so tracks use those; invalid elements are skipped.
        let reg: Vec<u32> = r.registered_image_ids();
        for (xyz, color, error, track) in points {
            let mut els: Vec<TrackElement> = Vec::new();
            for (a, b) in track {
                let image_id = reg[a as usize % reg.len()];
                let n = r.image(image_id).unwrap().points2d.len() as u32;
                if n == 0 { continue; }
                let el = TrackElement { image_id, point2d_idx: b % n };
                if r.image(image_id).unwrap().points2d[el.point2d_idx as usize].point3d_id.is_none() && !els.contains(&el) {
                    els.push(el);
                }
            }
            if let Ok(id) = r.add_point3d(Vector3::from(xyz), color, els) {
                *r.points3d_mut().find(|(i, ..)| *i == id).unwrap().3 = error;
            }
        }
        r
    }
}

fn registered_only(r: &Reconstruction) -> Reconstruction {
    let mut out = Reconstruction::new();
    out.cameras = r.cameras.clone();
    for im in r.images().values().filter(|i| i.is_registered()) {
        let mut clean = im.clone();
        clean.cam_from_world = None;
        for p in &mut clean.points2d {
            p.point3d_id = None;
        }
        out.add_image(clean).unwrap();
        out.register_image(im.image_id, im.cam_from_world.unwrap())
            .unwrap();
    }
    for (&id, p) in r.points3d() {
        out.insert_point3d(id, p.clone()).unwrap();
    }
    out
}

fn same_model(a: &Reconstruction, b: &Reconstruction) {
    let a = registered_only(a);
    assert_eq!(a.cameras, b.cameras);
    assert_eq!(a.points3d(), b.points3d());
    assert_eq!(a.images().len(), b.images().len());
    for (id, im) in a.images() {
        let other = b.image(*id).unwrap();
        assert_eq!(
            (&im.name, im.camera_id, &im.points2d),
            (&other.name, other.camera_id, &other.points2d)
        );
        assert_eq!(
            im.cam_from_world.unwrap().qvec_wxyz(),
            other.cam_from_world.unwrap().qvec_wxyz()
        );
        assert_eq!(
            im.cam_from_world.unwrap().tvec(),
            other.cam_from_world.unwrap().tvec()
        );
    }
}

fn parts<'a>(files: &'a [(&'static str, Vec<u8>)]) -> impl Fn(&str) -> Vec<u8> + 'a {
    move |n: &str| files.iter().find(|(f, _)| *f == n).unwrap().1.clone()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn binary_models_round_trip(r in reconstruction()) {
        let files = r.to_binary_files();
        let get = parts(&files);
        let (c, i, p, rg, fr) = (get("cameras.bin"), get("images.bin"), get("points3D.bin"), get("rigs.bin"), get("frames.bin"));
        let bytes = BinaryModelBytes { cameras: &c, images: &i, points3d: &p, rigs: Some(&rg), frames: Some(&fr) };
        let back = Reconstruction::from_binary_bytes("model", &bytes).unwrap();
        back.validate().unwrap();
        same_model(&r, &back);
        // And without rigs/frames (a COLMAP 3.x model).
        let legacy = BinaryModelBytes { rigs: None, frames: None, ..bytes };
        same_model(&r, &Reconstruction::from_binary_bytes("model", &legacy).unwrap());
    }

    #[test]
    fn text_models_round_trip(r in reconstruction()) {
        let d = tempfile::tempdir().unwrap();
        r.write_text(d.path()).unwrap();
        let back = Reconstruction::read_text(d.path()).unwrap();
        back.validate().unwrap();
        same_model(&r, &back);
    }

    #[test]
    fn corrupt_binary_models_never_panic(r in reconstruction(), which in 0usize..5, cut in any::<prop::sample::Index>(), flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4)) {
        let mut files = r.to_binary_files();
        let f = &mut files[which].1;
        for (at, v) in flips {
            if !f.is_empty() { let k = at.index(f.len()); f[k] ^= v; }
        }
        let keep = cut.index(f.len() + 1);
        f.truncate(keep);
        let get = parts(&files);
        let (c, i, p, rg, fr) = (get("cameras.bin"), get("images.bin"), get("points3D.bin"), get("rigs.bin"), get("frames.bin"));
        let bytes = BinaryModelBytes { cameras: &c, images: &i, points3d: &p, rigs: Some(&rg), frames: Some(&fr) };
        if let Ok(back) = Reconstruction::from_binary_bytes("model", &bytes) {
            // Whatever parses is internally consistent.
            back.validate().unwrap();
        }
    }

    #[test]
    fn ply_round_trips(xyz in proptest::collection::vec(proptest::array::uniform3(finite()), 0..40), normals in any::<bool>(), colors in any::<bool>(), enc in 0usize..3, double in any::<bool>()) {
        let n = xyz.len();
        let cloud = PointCloud {
            normals: normals.then(|| (0..n).map(|i| [i as f32, -0.5, 1e-3]).collect()),
            colors: colors.then(|| (0..n).map(|i| [i as u8, 255 - i as u8, 3]).collect()),
            xyz,
        };
        let encoding = [PlyEncoding::BinaryLittleEndian, PlyEncoding::Ascii, PlyEncoding::BinaryBigEndian][enc];
        let precision = if double { PlyPrecision::Double } else { PlyPrecision::Float };
        let bytes = ply_bytes(&cloud, PlyWriteOptions { encoding, precision }).unwrap();
        let (back, info) = parse_ply(std::path::Path::new("p.ply"), &bytes).unwrap();
        prop_assert_eq!(info.encoding, encoding);
        let mut want = cloud.clone();
        if !double { for p in &mut want.xyz { for v in p.iter_mut() { *v = *v as f32 as f64; } } }
        prop_assert_eq!(back, want);
    }

    #[test]
    fn corrupt_ply_never_panics(n in 0usize..20, enc in 0usize..3, cut in any::<prop::sample::Index>(), flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4)) {
        let cloud = PointCloud { xyz: (0..n).map(|i| [i as f64, 0.5, -1.0]).collect(), normals: None, colors: Some(vec![[1, 2, 3]; n]) };
        let encoding = [PlyEncoding::BinaryLittleEndian, PlyEncoding::Ascii, PlyEncoding::BinaryBigEndian][enc];
        let mut bytes = ply_bytes(&cloud, PlyWriteOptions { encoding, precision: PlyPrecision::Float }).unwrap();
        for (at, v) in flips { let k = at.index(bytes.len()); bytes[k] ^= v; }
        bytes.truncate(cut.index(bytes.len() + 1));
        let _ = parse_ply(std::path::Path::new("p.ply"), &bytes);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn database_contents_round_trip(
        kps in proptest::collection::vec((prop_oneof![Just(2usize), Just(4), Just(6)], proptest::collection::vec(-1e4..1e4f32, 0..60)), 2..5),
        desc in proptest::collection::vec(any::<u8>(), 0..256),
        m in proptest::collection::vec((any::<u32>(), any::<u32>()), 0..30),
        config in 0i64..10,
        swap in any::<bool>(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let mut db = Database::create(d.path().join("db.db")).unwrap();
        let matches: Vec<[u32; 2]> = m.iter().map(|&(a, b)| [a, b]).collect();
        let keypoints: Vec<Keypoints> = kps.iter().map(|(c, v)| Keypoints::new(*c, v[..v.len() / c * c].to_vec()).unwrap()).collect();
        let descriptors = Descriptors::from_u8(DescriptorType::Sift, 16, desc[..desc.len() / 16 * 16].to_vec()).unwrap();
        let mut g = TwoViewGeometry::new(TwoViewConfig::from_id(config), matches.clone());
        g.f = Some(nalgebra::Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0));
        let (a, b) = if swap { (2, 1) } else { (1, 2) };
        db.write(|w| {
            let c = w.add_camera(&Camera::default_guess(CameraModelId::SimpleRadial, 640, 480), false)?;
            for (i, k) in keypoints.iter().enumerate() {
                let id = w.add_image(&format!("{i}.png"), c)?;
                w.write_keypoints(id, k)?;
                w.write_descriptors(id, &descriptors)?;
            }
            w.write_matches(a, b, &matches)?;
            w.write_two_view_geometry(a, b, &g)
        }).unwrap();
        for (i, k) in keypoints.iter().enumerate() {
            prop_assert_eq!(&db.keypoints(i as u32 + 1).unwrap().unwrap(), k);
            prop_assert_eq!(&db.descriptors(i as u32 + 1).unwrap().unwrap(), &descriptors);
        }
        prop_assert_eq!(&db.matches(a, b).unwrap().unwrap(), &matches);
        let back = db.two_view_geometry(a, b).unwrap().unwrap();
        prop_assert_eq!(&back.inlier_matches, &matches);
        prop_assert_eq!(back.config, g.config);
        prop_assert_eq!(back.f, g.f);
        prop_assert_eq!(db.two_view_geometry(b, a).unwrap().unwrap().f, g.f.map(|f| f.transpose()));
    }
}
