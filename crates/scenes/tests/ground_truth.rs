//! Ground truth is self-consistent: the written COLMAP model's points project with the written
//! poses and intrinsics onto the written 2D observations (0.01 px), the renderer's ray through
//! each observation reaches its point, and depth maps agree with a brute-force ray-mesh
//! intersection that does not use the BVH.

mod common;

use std::collections::HashMap;

use endosfm_geometry::{Camera, Rigid3};
use endosfm_scenes::DEPTH_UNIT_MM;
use endosfm_scenes::{render_scene, RenderOptions, Renderer, Scene};
use nalgebra::{Vector2, Vector3};

struct TextModel {
    camera: Camera,
    images: HashMap<u64, (Rigid3, Vec<(f64, f64, i64)>)>,
    points: HashMap<i64, (Vector3<f64>, Vec<(u64, usize)>)>,
}

fn read_model(dir: &std::path::Path) -> TextModel {
    let lines = |f: &str| -> Vec<String> {
        std::fs::read_to_string(dir.join(f))
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#'))
            .map(String::from)
            .collect()
    };
    let cam_line = &lines("cameras.txt")[0];
    let tok: Vec<&str> = cam_line.split_whitespace().collect();
    let params: Vec<String> = tok[4..].iter().map(|s| s.to_string()).collect();
    let camera = Camera::from_params_str(
        tok[1],
        tok[2].parse().unwrap(),
        tok[3].parse().unwrap(),
        &params.join(","),
    )
    .unwrap();
    let mut images = HashMap::new();
    let im = lines("images.txt");
    for pair in im.chunks(2) {
        let t: Vec<f64> = pair[0]
            .split_whitespace()
            .take(8)
            .map(|s| s.parse().unwrap())
            .collect();
        let id = t[0] as u64;
        let pose = Rigid3::from_colmap([t[1], t[2], t[3], t[4]], [t[5], t[6], t[7]]);
        let p: Vec<&str> = pair[1].split_whitespace().collect();
        let obs = p
            .chunks(3)
            .map(|c| {
                (
                    c[0].parse().unwrap(),
                    c[1].parse().unwrap(),
                    c[2].parse().unwrap(),
                )
            })
            .collect();
        images.insert(id, (pose, obs));
    }
    let mut points = HashMap::new();
    for l in lines("points3D.txt") {
        let t: Vec<&str> = l.split_whitespace().collect();
        let xyz = Vector3::new(
            t[1].parse().unwrap(),
            t[2].parse().unwrap(),
            t[3].parse().unwrap(),
        );
        let track = t[8..]
            .chunks(2)
            .map(|c| (c[0].parse().unwrap(), c[1].parse().unwrap()))
            .collect();
        points.insert(t[0].parse().unwrap(), (xyz, track));
    }
    TextModel {
        camera,
        images,
        points,
    }
}

fn check_model(model: &str) {
    let spec = common::tiny(model);
    let dir = tempfile::tempdir().unwrap();
    let opts = RenderOptions {
        out: dir.path().to_path_buf(),
        frames: None,
        scale: 1.0,
        video: false,
        mesh: false,
    };
    let summary = render_scene(spec.clone(), &opts, &|_| {}).unwrap();
    assert_eq!(summary.frames, 6);
    let m = read_model(&dir.path().join("sparse/0_text"));
    // The binary model (written by the colmap crate) holds the same observations and reprojects exactly.
    let rec = endosfm_colmap::Reconstruction::read(dir.path().join("sparse/0")).unwrap();
    assert_eq!(rec.points3d().len(), m.points.len());
    assert!(
        rec.mean_reprojection_error() < 1e-6,
        "binary model reprojection {}",
        rec.mean_reprojection_error()
    );
    assert!(m.points.len() > 100, "only {} GT points", m.points.len());
    let scene = Scene::new(spec, 1.0).unwrap();
    let mesh = scene.mesh_at(0.0);
    let mut max_err: f64 = 0.0;
    let mut max_ray: f64 = 0.0;
    let mut n_obs = 0;
    for (pid, (xyz, track)) in &m.points {
        assert!(track.len() >= 2);
        for &(img, idx) in track {
            let (pose, obs) = &m.images[&img];
            let (x, y, back) = obs[idx];
            assert_eq!(back, *pid, "points2D and track disagree");
            let uv = m
                .camera
                .project(&pose.transform_point(xyz))
                .expect("GT point projects");
            max_err = max_err.max((uv - Vector2::new(x, y)).norm());
            // The renderer's ray through the recorded position hits the wall at the point.
            let ray = pose.rotation.inverse() * m.camera.unproject(&Vector2::new(x, y)).unwrap();
            let hit = mesh.intersect(&pose.center(), &ray, 1e-6).unwrap();
            max_ray = max_ray.max((pose.center() + ray * hit.t - xyz).norm());
            n_obs += 1;
        }
    }
    assert!(n_obs > 300);
    assert!(
        max_err < 0.01,
        "{model}: max reprojection error {max_err} px"
    );
    assert!(
        max_ray < 1e-4,
        "{model}: ray reaches {max_ray} mm from the point"
    );
    // Depth maps: compare with brute-force intersection on a pixel grid, and the PNG quantisation.
    let mut renderer = Renderer::new(&scene);
    let frame = renderer.render(0);
    let png = image::open(dir.path().join("depth/frame_000000.png"))
        .unwrap()
        .into_luma16();
    let (w, h) = (scene.camera.width as usize, scene.camera.height as usize);
    let pose = frame.cam_from_world;
    let c = pose.center();
    let mut compared = 0;
    for y in (1..h).step_by(9) {
        for x in (2..w).step_by(11) {
            let d = frame.depth[y * w + x] as f64;
            let stored = png.get_pixel(x as u32, y as u32).0[0] as f64 * DEPTH_UNIT_MM;
            if !scene.in_mask(x as f64 + 0.5, y as f64 + 0.5) {
                assert_eq!(d, 0.0);
                assert_eq!(stored, 0.0);
                continue;
            }
            let Some(b) = scene
                .camera
                .unproject(&Vector2::new(x as f64 + 0.5, y as f64 + 0.5))
            else {
                assert_eq!(d, 0.0, "no ray, no depth");
                continue;
            };
            let dir = pose.rotation.inverse() * b;
            let t = brute_force(&mesh, &c, &dir);
            match t {
                None => assert_eq!(d, 0.0),
                Some(t) => {
                    let z = t * b.z;
                    assert!(
                        (d - z).abs() < 1e-5 * z.max(1.0),
                        "depth {d} vs intersection {z} at ({x}, {y})"
                    );
                    assert!(
                        (stored - z).abs() <= 0.5 * DEPTH_UNIT_MM + 1e-9,
                        "png depth {stored} vs {z}"
                    );
                    compared += 1;
                }
            }
        }
    }
    assert!(compared > 30);
}

fn brute_force(mesh: &endosfm_scenes::Mesh, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    let n = mesh.segments;
    let mut best = f64::INFINITY;
    for i in 0..mesh.rings - 1 {
        for j in 0..n {
            let v = |ii: usize, jj: usize| mesh.verts[ii * n + jj % n];
            for (a, b, c) in [
                (v(i, j), v(i + 1, j), v(i + 1, j + 1)),
                (v(i, j), v(i + 1, j + 1), v(i, j + 1)),
            ] {
                // Plane intersection, then an inside test by barycentric signs (independent of the BVH code).
                let nrm = (b - a).cross(&(c - a));
                let den = nrm.dot(d);
                if den.abs() < 1e-15 {
                    continue;
                }
                let t = nrm.dot(&(a - o)) / den;
                if t <= 1e-6 || t >= best {
                    continue;
                }
                let p = o + d * t;
                let s1 = (b - a).cross(&(p - a)).dot(&nrm);
                let s2 = (c - b).cross(&(p - b)).dot(&nrm);
                let s3 = (a - c).cross(&(p - c)).dot(&nrm);
                if s1 >= -1e-12 && s2 >= -1e-12 && s3 >= -1e-12 {
                    best = t;
                }
            }
        }
    }
    best.is_finite().then_some(best)
}

#[test]
fn pinhole_ground_truth_is_self_consistent() {
    check_model("PINHOLE");
}

#[test]
fn fisheye_ground_truth_is_self_consistent() {
    check_model("OPENCV_FISHEYE");
}
