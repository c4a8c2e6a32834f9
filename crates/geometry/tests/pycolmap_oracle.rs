//! Cross-check against COLMAP itself (pycolmap 4.2.1): projection, unprojection, parameter
//! strings and rescaling for every supported model. Needs the project's Python venv (or env
//! `ENDOSFM_PYTHON`); prints "skipped: ..." without it unless `ENDOSFM_REQUIRE_ORACLES=1`.

use endosfm_geometry::{Camera, CameraModelId};
use nalgebra::{Vector2, Vector3};
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

fn python() -> Option<PathBuf> {
    let p = match std::env::var_os("ENDOSFM_PYTHON") {
        Some(p) => PathBuf::from(p),
        // The workspace root made canonical (a venv interpreter started through `..` may not
        // find its site-packages); the interpreter itself must stay the venv's symlink.
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .canonicalize()
            .unwrap_or_default()
            .join(".endosfm/venv/bin/python"),
    };
    if p.exists() {
        return Some(p);
    }
    if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
        panic!("ENDOSFM_REQUIRE_ORACLES=1 but no Python at {}", p.display());
    }
    println!("skipped: no Python oracle at {}", p.display());
    None
}

const SCRIPT: &str = r#"
import sys, numpy as np, pycolmap
cam = None
for line in sys.stdin:
    f = line.split()
    if f[0] == "CAM":
        cam = pycolmap.Camera(model=f[1], width=int(f[2]), height=int(f[3]),
                              params=[float(v) for v in f[4].split(",")])
        print("S", cam.params_to_string().replace(" ", ""))
        r = pycolmap.Camera(model=f[1], width=int(f[2]), height=int(f[3]), params=cam.params)
        r.rescale(int(f[5]), int(f[6]))
        print("R", ",".join(repr(float(v)) for v in r.params))
    elif f[0] == "P":
        uv = cam.img_from_cam(np.array([float(f[1]), float(f[2]), float(f[3])]))
        print("P", "none" if uv is None else "%r %r" % (float(uv[0]), float(uv[1])))
    elif f[0] == "I":
        xy = cam.cam_from_img(np.array([float(f[1]), float(f[2])]))
        print("I", "none" if xy is None else "%r %r" % (float(xy[0]), float(xy[1])))
"#;

#[test]
fn projection_matches_pycolmap() {
    let Some(py) = python() else { return };
    use CameraModelId as M;
    let cams = [
        (M::SimplePinhole, "500,320,240"),
        (M::Pinhole, "500,510,321.5,239.25"),
        (M::SimpleRadial, "500,320,240,-0.1"),
        (M::Radial, "500,320,240,-0.1,0.02"),
        (M::OpenCv, "500,510,320,240,-0.2,0.05,0.001,-0.0005"),
        (
            M::OpenCvFisheye,
            "717.21,717.48,735.36,552.80,-0.13893,-0.0012396,0.00091258,-4.07e-5",
        ),
        (
            M::FullOpenCv,
            "500,510,320,240,-0.2,0.05,0.001,-0.0005,0.01,0.1,0.01,0.001",
        ),
    ];
    let dirs: Vec<Vector3<f64>> = (0..40)
        .map(|i| {
            let theta = (i as f64 / 40.0) * 60f64.to_radians();
            let phi = i as f64 * 2.39996;
            let depth = 0.5 + (i % 7) as f64;
            Vector3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ) * depth
        })
        .collect();
    let mut input = String::new();
    let mut expected = Vec::new();
    for (model, params) in cams {
        let cam = Camera::from_params_str(model.name(), 640, 480, params).unwrap();
        input += &format!(
            "CAM {} 640 480 {} 320 200\n",
            model.name(),
            cam.params_string()
        );
        expected.push(('S', cam.clone(), Vector3::zeros()));
        expected.push(('R', cam.clone(), Vector3::zeros()));
        for d in &dirs {
            input += &format!("P {:e} {:e} {:e}\n", d.x, d.y, d.z);
            expected.push(('P', cam.clone(), *d));
        }
        for d in &dirs {
            let uv = cam.project(d).unwrap();
            input += &format!("I {:e} {:e}\n", uv.x, uv.y);
            expected.push(('I', cam.clone(), *d));
        }
    }
    let script = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(script.path(), SCRIPT).unwrap();
    let mut child = Command::new(&py)
        .arg(script.path())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start python");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "pycolmap script failed");
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), expected.len());
    let mut worst_p: f64 = 0.0;
    let mut worst_i: f64 = 0.0;
    for (line, (kind, cam, d)) in lines.iter().zip(&expected) {
        let (tag, rest) = line.split_once(' ').unwrap();
        assert_eq!(tag.chars().next(), Some(*kind));
        let nums = || -> Vec<f64> { rest.split([' ', ',']).map(|v| v.parse().unwrap()).collect() };
        match kind {
            // COLMAP writes parameters with 17 significant digits, exactly as we do.
            'S' => assert_eq!(rest, cam.params_string()),
            'R' => {
                let ours = cam.rescaled(320.0 / 640.0, 200.0 / 480.0, 320, 200);
                assert_eq!(nums(), ours.params, "{} rescale", cam.model);
            }
            'P' => {
                let uv = cam.project(d).unwrap();
                let v = nums();
                let err = (uv - Vector2::new(v[0], v[1])).norm();
                worst_p = worst_p.max(err);
                assert!(
                    err < 1e-9,
                    "{} project {d:?}: ours {uv:?} colmap {v:?}",
                    cam.model
                );
            }
            'I' => {
                let v = nums();
                let truth = Vector2::new(d.x / d.z, d.y / d.z);
                let ours = cam.cam_from_img(&cam.project(d).unwrap()).unwrap();
                // Ours is at least as close to the true ray as COLMAP's (whose iterative
                // undistortion stops near 1e-10 in normalized units).
                let e_colmap = (Vector2::new(v[0], v[1]) - truth).norm();
                let e_ours = (ours - truth).norm();
                worst_i = worst_i.max((ours - Vector2::new(v[0], v[1])).norm());
                assert!(
                    e_ours < 1e-12 && e_colmap < 1e-6,
                    "{} unproject: ours {e_ours} colmap {e_colmap}",
                    cam.model
                );
            }
            _ => unreachable!(),
        }
    }
    println!("max |uv - colmap| = {worst_p:e} px, max |xy - colmap| = {worst_i:e}");
}
