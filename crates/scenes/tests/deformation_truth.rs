//! The deformation ground truth of a rendered scene (`gt/deformation.json`, `gt/points.csv`,
//! `gt/rest_mesh.ply`) against the analytic field and the renderer's own moving mesh: a point's
//! rest position plus the file's displacement is the deformed mesh's point, and projects onto the
//! observations recorded in the ground-truth model.

mod common;

use endosfm_colmap::Reconstruction;
use endosfm_scenes::{render_scene, DeformationTruth, RenderOptions, Scene, SceneSpec};
use endosfm_scenes::{ContractionSpec, DeformationSpec};
use nalgebra::{Vector2, Vector3};

fn deforming_tiny() -> SceneSpec {
    let mut spec = common::tiny("PINHOLE");
    spec.deformation = Some(DeformationSpec {
        amplitude_mm: 1.0,
        wavelength_mm: 40.0,
        speed_mm_s: 20.0,
        contractions: vec![ContractionSpec {
            s_mm: 45.0,
            t_s: 0.3,
            depth_mm: 2.0,
            width_mm: 8.0,
            duration_s: 0.2,
        }],
    });
    spec
}

fn render(spec: SceneSpec, dir: &std::path::Path, mesh: bool) {
    let opts = RenderOptions {
        out: dir.to_path_buf(),
        frames: Some(4),
        scale: 1.0,
        video: false,
        mesh,
    };
    render_scene(spec, &opts, &|_| {}).unwrap();
}

#[test]
fn truth_file_reproduces_the_deformed_surface_and_the_observations() {
    let dir = tempfile::tempdir().unwrap();
    let spec = deforming_tiny();
    render(spec.clone(), dir.path(), true);
    let truth = DeformationTruth::read(dir.path()).unwrap();
    let scene = Scene::new(spec.clone(), 1.0).unwrap();
    let d = spec.deformation.as_ref().unwrap();
    assert_eq!(truth.frames.len(), 4);
    assert_eq!(truth.rings, scene.tube.rings());
    // δr per ring is the analytic field at the frame's time.
    for f in &truth.frames {
        assert_eq!(f.time_s, scene.frame_time(f.frame));
        for (i, &dr) in f.dr_mm.iter().enumerate() {
            let want = d.displacement(i as f64 * truth.step_mm, f.time_s);
            assert!((dr - want).abs() < 1e-12, "ring {i} frame {}", f.frame);
        }
        assert!(f.max_abs_mm > 0.5 && f.max_abs_mm <= 3.0 + 1e-9);
    }
    // Points: rest position + displacement = the renderer's mesh at that time, and projects
    // onto the model's observation.
    let csv = std::fs::read_to_string(dir.path().join("gt/points.csv")).unwrap();
    let model = Reconstruction::read(dir.path().join("sparse/0")).unwrap();
    let meshes: Vec<_> = truth
        .frames
        .iter()
        .map(|f| scene.tube.mesh(f.time_s))
        .collect();
    let rest = scene.tube.rest_mesh();
    let (mut checked, mut observed) = (0, 0);
    for line in csv.lines().filter(|l| !l.starts_with('#')) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let (id, s, theta) = (v[0] as u64, v[1], v[2]);
        let x_rest = Vector3::new(v[3], v[4], v[5]);
        assert!((rest.point_at(s, theta).unwrap() - x_rest).norm() < 1e-9);
        for (k, mesh) in meshes.iter().enumerate() {
            let x = x_rest + truth.displacement(k, s, theta).unwrap();
            let want = mesh.point_at(s, theta).unwrap();
            assert!((x - want).norm() < 1e-9, "point {id} frame {k}");
            checked += 1;
        }
        let p = model.point3d(id).expect("points.csv ids are sparse/0 ids");
        // sparse/0 holds the t = 0 position.
        let x0 = x_rest + truth.displacement(0, s, theta).unwrap();
        assert!((p.xyz - x0).norm() < 1e-9);
        for el in &p.track {
            let img = model.image(el.image_id).unwrap();
            let k = el.image_id as usize - 1;
            let x = x_rest + truth.displacement(k, s, theta).unwrap();
            let pc = img.cam_from_world.unwrap().transform_point(&x);
            let uv = scene.camera.project(&pc).unwrap();
            let obs: Vector2<f64> = img.points2d[el.point2d_idx as usize].xy;
            assert!((uv - obs).norm() < 0.01, "point {id} image {}", el.image_id);
            observed += 1;
        }
    }
    assert!(checked > 100 && observed > 100, "{checked} {observed}");
    // The rest mesh has the grid's vertices.
    let ply = std::fs::read(dir.path().join("gt/rest_mesh.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..400]);
    assert!(header.contains(&format!("element vertex {}", truth.rings * truth.segments)));
    assert!(header.contains("rest surface"));
}

#[test]
fn rigid_scene_writes_no_deformation_files_and_off_writes_zeros() {
    let dir = tempfile::tempdir().unwrap();
    render(common::tiny("PINHOLE"), &dir.path().join("rigid"), false);
    assert!(!dir.path().join("rigid/gt/deformation.json").exists());
    assert!(!dir.path().join("rigid/gt/points.csv").exists());
    let mut off = common::tiny("PINHOLE");
    off.deformation = Some(DeformationSpec {
        amplitude_mm: 0.0,
        wavelength_mm: 70.0,
        speed_mm_s: 0.0,
        contractions: vec![],
    });
    render(off, &dir.path().join("off"), false);
    let truth = DeformationTruth::read(&dir.path().join("off")).unwrap();
    assert!(truth
        .frames
        .iter()
        .all(|f| f.max_abs_mm == 0.0 && f.dr_mm.iter().all(|&d| d == 0.0)));
    // Frames, depth and the model are those of the rigid scene.
    for f in [
        "images/frame_000002.png",
        "depth/frame_000003.png",
        "sparse/0/points3D.bin",
    ] {
        assert_eq!(
            std::fs::read(dir.path().join("rigid").join(f)).unwrap(),
            std::fs::read(dir.path().join("off").join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn unreadable_truth_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt");
    std::fs::create_dir_all(&gt).unwrap();
    std::fs::write(gt.join("deformation.json"), "{\"format\": 3}").unwrap();
    let e = DeformationTruth::read(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("deformation.json") && e.contains("not a deformation file"),
        "{e}"
    );
    let missing = DeformationTruth::read(&dir.path().join("nope")).unwrap_err();
    assert!(missing.to_string().contains("nope"), "{missing}");
}

#[test]
fn a_contraction_deeper_than_the_wall_is_rejected() {
    let mut spec = deforming_tiny();
    spec.deformation.as_mut().unwrap().contractions[0].depth_mm = 30.0;
    match Scene::new(spec, 1.0) {
        Err(endosfm_scenes::SceneError::Invalid { field, message, .. }) => {
            assert_eq!(field, "deformation");
            assert!(message.contains("cross the centerline"), "{message}");
        }
        Err(e) => panic!("unexpected {e}"),
        Ok(_) => panic!("accepted a 30 mm contraction in an 18 mm tube"),
    }
}
