//! Oracle: pycolmap reads the ground-truth model (binary and text) and finds the same images,
//! points, observations and a reprojection error of (almost) zero; plyfile reads the mesh.
//! Skipped (with a message) when the Python venv is missing, unless ENDOSFM_REQUIRE_ORACLES=1.

mod common;

use std::path::PathBuf;
use std::process::Command;

use endosfm_scenes::{render_scene, RenderOptions};

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ENDOSFM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.endosfm/venv/bin/python");
    p.exists().then_some(p)
}

#[test]
fn pycolmap_reads_ground_truth_model_and_plyfile_reads_mesh() {
    let Some(py) = python() else {
        if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
            panic!("ENDOSFM_REQUIRE_ORACLES=1 but no Python venv (set ENDOSFM_PYTHON)");
        }
        eprintln!("skipped: no Python oracle (.endosfm/venv or ENDOSFM_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let opts = RenderOptions {
        out: dir.path().to_path_buf(),
        frames: Some(4),
        scale: 1.0,
        video: false,
        mesh: true,
    };
    let s = render_scene(common::tiny("OPENCV_FISHEYE"), &opts, &|_| {}).unwrap();
    let script = r#"
import sys, pycolmap, plyfile, numpy as np
out = sys.argv[1]
for sub in ("sparse/0", "sparse/0_text"):
    r = pycolmap.Reconstruction(out + "/" + sub)
    obs = sum(len(p.track.elements) for p in r.points3D.values())
    print(sub, r.num_reg_images(), r.num_points3D(), obs, r.compute_mean_reprojection_error())
    cam = r.cameras[1]
    print("camera", cam.model.name, cam.width, cam.height)
ply = plyfile.PlyData.read(out + "/mesh.ply")
print("ply", ply["vertex"].count, ply["face"].count)
"#;
    let o = Command::new(&py)
        .arg("-c")
        .arg(script)
        .arg(dir.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "python failed: {}\n{}",
        text,
        String::from_utf8_lossy(&o.stderr)
    );
    let lines: Vec<&str> = text.lines().collect();
    for l in lines.iter().filter(|l| l.starts_with("sparse")) {
        let t: Vec<&str> = l.split_whitespace().collect();
        assert_eq!(t[1].parse::<usize>().unwrap(), 4, "{l}");
        assert_eq!(t[2].parse::<usize>().unwrap(), s.points3d, "{l}");
        assert_eq!(t[3].parse::<usize>().unwrap(), s.observations, "{l}");
        let err: f64 = t[4].parse().unwrap();
        assert!(err < 1e-6, "pycolmap reprojection error {err}");
    }
    assert!(lines.contains(&"camera OPENCV_FISHEYE 96 80"), "{text}");
    let ply: Vec<&str> = lines
        .iter()
        .find(|l| l.starts_with("ply"))
        .unwrap()
        .split_whitespace()
        .collect();
    let (nv, nf): (usize, usize) = (ply[1].parse().unwrap(), ply[2].parse().unwrap());
    assert_eq!(nf, 2 * (nv - 120), "faces of a 120-column tube grid");
}
