//! Camera model benchmark: nanoseconds per `project`, `project_with_jacobians` and `unproject`
//! for every supported model, single thread.
//!
//! `cargo run --release -p endosfm-bench --bin geometry -- [--points N] [--reps R]`
//!
//! Points are a fixed, seeded cloud of directions up to 60° off axis (the EndoMapper fisheye
//! calibration for OPENCV_FISHEYE); each figure is the best of R passes over N points.

use std::hint::black_box;
use std::time::Instant;

use endosfm_geometry::nalgebra::{Vector2, Vector3};
use endosfm_geometry::{Camera, CameraModelId as M};

fn main() -> anyhow::Result<()> {
    let mut points = 100_000usize;
    let mut reps = 5usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--points" => points = args.next().unwrap_or_default().parse()?,
            "--reps" => reps = args.next().unwrap_or_default().parse()?,
            other => anyhow::bail!("unknown argument {other} (expected --points N, --reps R)"),
        }
    }
    let cams = [
        (M::SimplePinhole, "500,320,240"),
        (M::Pinhole, "500,510,320,240"),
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
    // Golden-angle spiral: deterministic and evenly spread over the 60° cone.
    let dirs: Vec<Vector3<f64>> = (0..points)
        .map(|i| {
            let f = (i as f64 + 0.5) / points as f64;
            let theta = (1.0 - f * (1.0 - 60f64.to_radians().cos())).acos();
            let phi = i as f64 * 2.399_963_229_728_653;
            Vector3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ) * (1.0 + (i % 5) as f64)
        })
        .collect();
    println!(
        "{:<16} {:>12} {:>14} {:>12}   ({} points, best of {} passes)",
        "model", "project ns", "proj+jac ns", "unproject ns", points, reps
    );
    for (model, params) in cams {
        let cam = Camera::from_params_str(model.name(), 640, 480, params)?;
        let pixels: Vec<Vector2<f64>> = dirs.iter().map(|d| cam.project(d).unwrap()).collect();
        let time = |f: &dyn Fn() -> f64| {
            (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    black_box(f());
                    t.elapsed().as_secs_f64() * 1e9 / points as f64
                })
                .fold(f64::INFINITY, f64::min)
        };
        let p = time(&|| {
            dirs.iter()
                .map(|d| cam.project(black_box(d)).map_or(0.0, |uv| uv.x))
                .sum()
        });
        let j = time(&|| {
            dirs.iter()
                .map(|d| {
                    cam.project_with_jacobians(black_box(d))
                        .map_or(0.0, |j| j.d_params[(0, 3)] + j.d_point[(1, 2)])
                })
                .sum()
        });
        let u = time(&|| {
            pixels
                .iter()
                .map(|uv| cam.unproject(black_box(uv)).map_or(0.0, |r| r.z))
                .sum()
        });
        println!("{:<16} {:>12.1} {:>14.1} {:>12.1}", model.name(), p, j, u);
    }
    Ok(())
}
