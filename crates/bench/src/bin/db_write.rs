//! COLMAP database bulk-write benchmark: N images x K keypoints (plus one camera), written the way
//! extraction does it (one transaction per batch of images, cached prepared statements, WAL),
//! then read back and checked.
//!
//! `cargo run --release -p endosfm-bench --bin db_write -- [--images N] [--keypoints K] [--cols 2|4|6]
//!  [--batch B] [--descriptors D] [--dir DIR]`
//!
//! Defaults: 10,000 images x 4,096 keypoints, 2 columns, batches of 500, no descriptors. The
//! target (issue 3) is under 10 s for the defaults on the 2-core CI VM. The database goes to a
//! fresh file under DIR (default: the system temp dir) and is deleted afterwards.

use std::time::Instant;

use endosfm_colmap::{Database, DescriptorType, Descriptors, Keypoints};
use endosfm_geometry::{Camera, CameraModelId};

fn main() -> anyhow::Result<()> {
    let (mut images, mut keypoints, mut cols, mut batch, mut desc_dim) =
        (10_000usize, 4_096usize, 2usize, 500usize, 0usize);
    let mut dir = std::env::temp_dir();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))
        };
        match a.as_str() {
            "--images" => images = value()?.parse()?,
            "--keypoints" => keypoints = value()?.parse()?,
            "--cols" => cols = value()?.parse()?,
            "--batch" => batch = value()?.parse::<usize>()?.max(1),
            "--descriptors" => desc_dim = value()?.parse()?,
            "--dir" => dir = value()?.into(),
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    let path = dir.join(format!("endosfm-db-write-bench-{}.db", std::process::id()));
    let _ = std::fs::remove_file(&path);
    // Deterministic, distinct keypoints per image (no RNG cost inside the timed loop).
    let make = |i: usize| -> Keypoints {
        let data: Vec<f32> = (0..keypoints * cols)
            .map(|k| ((k * 7919 + i * 104729) % 640_000) as f32 * 0.001 + 0.5)
            .collect();
        Keypoints::new(cols, data).expect("2, 4 or 6 columns")
    };
    let descriptors = (desc_dim > 0).then(|| {
        let v: Vec<f32> = (0..keypoints * desc_dim)
            .map(|k| (k % 97) as f32 / 97.0)
            .collect();
        Descriptors::from_f32(DescriptorType::AlikedN32, desc_dim, &v).expect("whole rows")
    });
    let prepared: Vec<Keypoints> = (0..batch.min(images)).map(make).collect();

    let t0 = Instant::now();
    let mut db = Database::create(&path)?;
    let cam = Camera::default_guess(CameraModelId::OpenCvFisheye, 1440, 1080);
    let camera_id = db.write(|w| w.add_camera(&cam, true))?;
    let mut written = 0usize;
    while written < images {
        let n = batch.min(images - written);
        db.write(|w| {
            for k in 0..n {
                let i = written + k;
                let id = w.add_image(&format!("frame_{i:06}.png"), camera_id)?;
                w.write_keypoints(id, &prepared[k % prepared.len()])?;
                if let Some(d) = &descriptors {
                    w.write_descriptors(id, d)?;
                }
            }
            Ok(())
        })?;
        written += n;
    }
    drop(db); // checkpoint + close: part of the cost of a usable file
    let write_s = t0.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path)?.len();

    let t1 = Instant::now();
    let db = Database::open_read_only(&path)?;
    let mut total = 0usize;
    for image in db.images()? {
        let k = db
            .keypoints(image.image_id)?
            .ok_or_else(|| anyhow::anyhow!("image {} lost its keypoints", image.image_id))?;
        anyhow::ensure!(
            k.len() == keypoints && k.cols() == cols,
            "image {}: wrong keypoints read back",
            image.image_id
        );
        total += k.len();
    }
    let read_s = t1.elapsed().as_secs_f64();
    anyhow::ensure!(total == images * keypoints, "read back {total} keypoints");
    drop(db);
    let _ = std::fs::remove_file(&path);

    let mb = size as f64 / 1e6;
    println!(
        "db_write: {images} images x {keypoints} keypoints x {cols} cols{} in batches of {batch}",
        if desc_dim > 0 {
            format!(" + {desc_dim}-d float descriptors")
        } else {
            String::new()
        }
    );
    println!(
        "  write: {write_s:.2} s ({:.0} images/s, {:.0} MB/s), file {mb:.0} MB",
        images as f64 / write_s,
        mb / write_s
    );
    println!(
        "  read back + check: {read_s:.2} s ({:.0} images/s)",
        images as f64 / read_s
    );
    Ok(())
}
