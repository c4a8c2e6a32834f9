//! Shared helpers of the integration tests: ffmpeg discovery (skip or fail) and tiny test videos
//! encoded by ffmpeg itself from frames drawn here.
#![allow(dead_code)]

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use endosfm_video::FfmpegTools;
use image::GrayImage;

/// The ffmpeg tools, or `None` (with a "skipped" message) when they are missing, unless
/// `ENDOSFM_REQUIRE_ORACLES=1`, in which case a missing ffmpeg fails the test.
pub fn tools(test: &str) -> Option<FfmpegTools> {
    match FfmpegTools::locate() {
        Ok(t) => Some(t),
        Err(e) => {
            if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
                panic!("{test}: ffmpeg is required (ENDOSFM_REQUIRE_ORACLES=1): {e}");
            }
            eprintln!("skipped: {test}: {e}");
            None
        }
    }
}

/// Runs ffmpeg with `args` (quiet, overwrite) and panics with its stderr on failure.
pub fn ffmpeg(tools: &FfmpegTools, args: &[&str]) {
    let out = Command::new(&tools.ffmpeg)
        .args(["-hide_banner", "-nostdin", "-y", "-v", "error"])
        .args(args)
        .output()
        .expect("ffmpeg runs");
    assert!(
        out.status.success(),
        "ffmpeg {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Encodes gray frames with ffmpeg: raw frames on stdin at `rate` ("25" or "30000/1001"),
/// `codec` arguments before the output path.
pub fn encode_gray(
    tools: &FfmpegTools,
    frames: &[GrayImage],
    rate: &str,
    codec: &[&str],
    out: &Path,
) {
    let (w, h) = frames[0].dimensions();
    let mut child = Command::new(&tools.ffmpeg)
        .args([
            "-hide_banner",
            "-y",
            "-v",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "gray",
        ])
        .args(["-s", &format!("{w}x{h}"), "-r", rate, "-i", "pipe:0"])
        .args(codec)
        .arg(out)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("ffmpeg starts");
    let mut stdin = child.stdin.take().unwrap();
    let data: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.as_raw().iter().copied())
        .collect();
    let writer = std::thread::spawn(move || {
        stdin.write_all(&data).unwrap();
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    assert!(
        out.status.success(),
        "encoding failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Lossless gray FFV1 in Matroska: decoded frames equal the drawn ones bit for bit.
pub const LOSSLESS: &[&str] = &["-c:v", "ffv1", "-pix_fmt", "gray"];
/// Ordinary H.264 (what endoscopy recorders write).
pub const H264: &[&str] = &[
    "-c:v",
    "libx264",
    "-preset",
    "ultrafast",
    "-crf",
    "12",
    "-pix_fmt",
    "yuv420p",
];

/// A deterministic pseudo-random texture value (integer hash), so tests need no RNG crate.
pub fn hash(x: i64, y: i64, seed: u64) -> u8 {
    let mut v = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    v ^= v >> 29;
    v = v.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    v ^= v >> 32;
    (v & 0xFF) as u8
}

/// A textured frame: smooth blobs plus fine detail, translated by (dx, dy) pixels so that
/// consecutive frames show motion. Values stay in 40..=215 (no clipping, no black).
pub fn textured(w: u32, h: u32, dx: i64, dy: i64, seed: u64) -> GrayImage {
    GrayImage::from_fn(w, h, |x, y| {
        let (u, v) = (x as i64 + dx, y as i64 + dy);
        // 4x4 cells of random values give strong, sharp edges (large Laplacian variance).
        let coarse = hash(u.div_euclid(4), v.div_euclid(4), seed) as i64;
        let fine = hash(u, v, seed ^ 7) as i64;
        image::Luma([(40 + (coarse * 3 + fine) * 175 / (4 * 255)) as u8])
    })
}

/// A 3x3 box blur applied `passes` times (a strong defocus for 3 or more passes).
pub fn box_blur(img: &GrayImage, passes: usize) -> GrayImage {
    let mut cur = img.clone();
    let (w, h) = img.dimensions();
    for _ in 0..passes {
        let src = cur.clone();
        cur = GrayImage::from_fn(w, h, |x, y| {
            let mut s = 0u32;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as u32;
                    let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as u32;
                    s += src.get_pixel(xx, yy)[0] as u32;
                }
            }
            image::Luma([((s + 4) / 9) as u8])
        });
    }
    cur
}

/// Blacks out everything outside the circle of centre (cx, cy) and radius r: a pixel is inside
/// when its centre (x + 0.5, y + 0.5) lies within the circle.
pub fn apply_scope_circle(img: &mut GrayImage, cx: f64, cy: f64, r: f64) {
    for (x, y, p) in img.enumerate_pixels_mut() {
        let (px, py) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
        if px * px + py * py > r * r {
            p[0] = 0;
        }
    }
}
