//! COLMAP model and PLY I/O benchmark: a synthetic model (I images x P 2D points each, N 3D
//! points with tracks of length L) written and read in the binary and text formats, and its
//! points written and read as binary and ASCII PLY. Every read is checked against the original.
//!
//! `cargo run --release -p endosfm-bench --bin model_io -- [--images I] [--points2d P] [--points3d N]
//!  [--track L] [--dir DIR]`
//!
//! Defaults: 1,000 images x 4,000 2D points, 250,000 3D points, tracks of 8 (2 M observations).

use std::time::Instant;

use endosfm_colmap::ply::{
    read_ply, write_ply, PlyEncoding, PlyPrecision, PlyWriteOptions, PointCloud,
};
use endosfm_colmap::{Image, ModelFormat, Point2D, Reconstruction, TrackElement};
use endosfm_geometry::nalgebra::{UnitQuaternion, Vector3};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};

fn main() -> anyhow::Result<()> {
    let (mut images, mut points2d, mut points3d, mut track) =
        (1_000u32, 4_000u32, 250_000u32, 8u32);
    let mut dir = std::env::temp_dir();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))
        };
        match a.as_str() {
            "--images" => images = value()?.parse()?,
            "--points2d" => points2d = value()?.parse()?,
            "--points3d" => points3d = value()?.parse()?,
            "--track" => track = value()?.parse()?,
            "--dir" => dir = value()?.into(),
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    anyhow::ensure!(
        (points3d as u64) * (track as u64) <= (images as u64) * (points2d as u64)
            && track <= images,
        "not enough 2D points for the tracks"
    );
    let t = Instant::now();
    let mut rec = Reconstruction::new();
    rec.add_camera(
        1,
        Camera::default_guess(CameraModelId::OpenCvFisheye, 1440, 1080),
    );
    for i in 1..=images {
        let pts = (0..points2d)
            .map(|k| {
                Point2D::new(
                    (k % 1440) as f64 + 0.25,
                    (k / 1440) as f64 + i as f64 * 1e-3,
                )
            })
            .collect();
        rec.add_image(Image::new(i, 1, format!("frame_{i:06}.png"), pts))?;
        let q = UnitQuaternion::from_euler_angles(i as f64 * 1e-3, 0.2, -0.1);
        rec.register_image(i, Rigid3::new(q, Vector3::new(i as f64 * 0.01, 0.0, 1.0)))?;
    }
    // Point p is seen by images (p + j * stride) mod I for j < L, at the next free 2D index.
    let mut next_free = vec![0u32; images as usize];
    let stride = (images / track).max(1);
    for p in 0..points3d {
        let els: Vec<TrackElement> = (0..track)
            .map(|j| {
                let im = ((p + j * stride) % images) as usize;
                let idx = next_free[im];
                next_free[im] += 1;
                TrackElement {
                    image_id: im as u32 + 1,
                    point2d_idx: idx,
                }
            })
            .collect();
        let xyz = Vector3::new(
            p as f64 * 1e-4,
            (p % 977) as f64 * 1e-3,
            5.0 + (p % 13) as f64,
        );
        rec.add_point3d(xyz, [(p % 256) as u8, 128, 64], els)?;
    }
    println!(
        "model: {images} images x {points2d} 2D points, {points3d} 3D points x track {track} ({} observations); built in {:.2} s",
        rec.num_observations(),
        t.elapsed().as_secs_f64()
    );
    let base = dir.join(format!("endosfm-model-io-bench-{}", std::process::id()));
    for (format, name) in [(ModelFormat::Binary, "binary"), (ModelFormat::Text, "text")] {
        let d = base.join(name);
        let t = Instant::now();
        rec.write(&d, format)?;
        let w = t.elapsed().as_secs_f64();
        let size: u64 = std::fs::read_dir(&d)?
            .map(|e| {
                e.map(|e| e.metadata().map(|m| m.len()).unwrap_or(0))
                    .unwrap_or(0)
            })
            .sum();
        let t = Instant::now();
        let back = Reconstruction::read(&d)?;
        let r = t.elapsed().as_secs_f64();
        anyhow::ensure!(
            back.points3d() == rec.points3d(),
            "{name}: points differ after the round trip"
        );
        anyhow::ensure!(
            back.num_observations() == rec.num_observations(),
            "{name}: observations differ"
        );
        println!(
            "  {name:<6} model: write {w:.2} s, read + validate {r:.2} s, {:.0} MB",
            size as f64 / 1e6
        );
    }
    let cloud = PointCloud::from_reconstruction(&rec);
    for (encoding, name) in [
        (PlyEncoding::BinaryLittleEndian, "binary"),
        (PlyEncoding::Ascii, "ascii"),
    ] {
        let path = base.join(format!("points_{name}.ply"));
        let t = Instant::now();
        write_ply(
            &path,
            &cloud,
            PlyWriteOptions {
                encoding,
                precision: PlyPrecision::Float,
            },
        )?;
        let w = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (back, _) = read_ply(&path)?;
        let r = t.elapsed().as_secs_f64();
        anyhow::ensure!(
            back.len() == cloud.len() && back.colors == cloud.colors,
            "{name} PLY differs"
        );
        println!(
            "  {name:<6} PLY ({} points): write {w:.2} s, read {r:.2} s",
            cloud.len()
        );
    }
    std::fs::remove_dir_all(&base)?;
    Ok(())
}
