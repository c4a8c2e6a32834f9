//! Video ingestion throughput: decode + frame selection + endoscope mask + specularity weights.
//!
//! `cargo run --release -p endosfm-bench --bin video [-- FRAMES]`
//!
//! Draws a synthetic endoscopy-like clip (moving texture, shading, moving specular highlights,
//! black border outside an image circle), encodes it with ffmpeg/libx264 at two source sizes
//! (640x512, and 1350x1080 as a C3VD-sized recording resized to 640 px), then times the
//! ingestion pass the pipeline runs, in one decoding pass: the endoscope mask from the first 30
//! frames ("mask" column, includes decoding them), then for every frame decode, selection
//! (exposure, Laplacian blur, motion) and the specularity weight map of each kept frame.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use endosfm_video::image::{GrayImage, Luma};
use endosfm_video::{
    specularity_weight, DecodeOptions, EndoscopeMask, FfmpegTools, FrameSelector, FrameSource,
    MaskOptions, SelectionOptions,
};

fn hash(x: i64, y: i64) -> u32 {
    let mut v = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    v ^= v >> 29;
    v = v.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    v ^= v >> 32;
    v as u32
}

/// A large tissue-like texture: blobs at three scales, values 60..200.
fn texture(w: usize, h: usize) -> Vec<u8> {
    let cell = |x: usize, y: usize, s: usize| (hash((x / s) as i64, (y / s) as i64) & 0xFF) as i32;
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let v = (cell(x, y, 16) * 2 + cell(x, y, 5) + cell(x, y, 2)) / 4;
            (60 + v * 140 / 255) as u8
        })
        .collect()
}

fn draw_frame(tex: &[u8], tw: usize, w: u32, h: u32, i: u32) -> GrayImage {
    let s = w as f64 / 640.0;
    let (ox, oy) = ((i as f64 * 2.5 * s) as usize, (i as f64 * 1.2 * s) as usize);
    let (cx, cy, r) = (w as f64 / 2.0, h as f64 / 2.0, h as f64 * 0.55);
    GrayImage::from_fn(w, h, |x, y| {
        let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
        let d2 = dx * dx + dy * dy;
        if d2 > r * r {
            return Luma([0]);
        }
        let t = tex[(y as usize + oy) * tw + x as usize + ox] as f64;
        // Vignetting and a moving highlight.
        let shade = 1.0 - 0.5 * d2 / (r * r);
        let (hx, hy) = (
            cx + 0.3 * r * (i as f64 * 0.05).cos(),
            cy + 0.3 * r * (i as f64 * 0.07).sin(),
        );
        let hl = (-((x as f64 - hx).powi(2) + (y as f64 - hy).powi(2)) / (2.0 * (6.0 * s).powi(2)))
            .exp();
        Luma([(t * shade + 255.0 * hl).min(255.0) as u8])
    })
}

fn make_video(tools: &FfmpegTools, w: u32, h: u32, frames: u32, out: &Path) {
    let tw = w as usize + (frames as usize * 3 * w as usize) / 640 + 8;
    let th = h as usize + (frames as usize * 2 * w as usize) / 640 + 8;
    let tex = texture(tw, th);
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
        .args(["-s", &format!("{w}x{h}"), "-r", "30", "-i", "pipe:0"])
        .args([
            "-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p",
        ])
        .arg(out)
        .stdin(Stdio::piped())
        .spawn()
        .expect("ffmpeg starts");
    let mut stdin = child.stdin.take().unwrap();
    for i in 0..frames {
        stdin
            .write_all(draw_frame(&tex, tw, w, h, i).as_raw())
            .unwrap();
    }
    drop(stdin);
    assert!(child.wait().unwrap().success(), "encoding failed");
}

struct Run {
    frames: u64,
    kept: u64,
    mask_s: f64,
    pass_s: f64,
    decode_only_s: f64,
}

/// One pass: the mask from the first 30 frames (buffered), then every frame.
fn run(path: &Path, opts: &DecodeOptions) -> Run {
    let t0 = Instant::now();
    let mut src = FrameSource::open(path, opts).unwrap();
    let (mask, first) =
        EndoscopeMask::detect_from_first(&mut src, 30, &MaskOptions::default()).unwrap();
    let mask_s = t0.elapsed().as_secs_f64();
    let mut sel = FrameSelector::new(SelectionOptions::default()).with_mask(mask.mask.clone());
    let (mut frames, mut kept) = (0u64, 0u64);
    let mut checksum = 0f64;
    let mut take = |decided: Vec<(endosfm_video::Frame, endosfm_video::FrameDecision)>| {
        for (f, d) in decided {
            frames += 1;
            if d.kept() {
                kept += 1;
                let w = specularity_weight(&f.gray);
                checksum += w.as_raw()[w.as_raw().len() / 2] as f64;
            }
        }
    };
    for f in first.into_iter().map(Ok).chain(&mut src) {
        take(sel.push(f.unwrap()));
    }
    take(sel.finish());
    let pass_s = t0.elapsed().as_secs_f64() - mask_s;
    std::hint::black_box(checksum);
    let t2 = Instant::now();
    let n = FrameSource::open(path, opts).unwrap().count();
    let decode_only_s = t2.elapsed().as_secs_f64();
    assert_eq!(n as u64, frames);
    Run {
        frames,
        kept,
        mask_s,
        pass_s,
        decode_only_s,
    }
}

fn main() {
    let frames: u32 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(600);
    let tools = FfmpegTools::locate().unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    let dir = std::env::temp_dir().join(format!("endosfm-bench-video-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    println!("| source | delivered | frames | kept | mask (s) | pass (s) | decode only (fps) | total (fps) |");
    println!("|---|---|---|---|---|---|---|---|");
    for (w, h) in [(640u32, 512u32), (1350, 1080)] {
        let path = dir.join(format!("clip_{w}x{h}.mp4"));
        make_video(&tools, w, h, frames, &path);
        let opts = DecodeOptions {
            max_side: Some(640),
            ..Default::default()
        };
        let g = FrameSource::open(&path, &opts)
            .unwrap()
            .geometry()
            .to_owned();
        let r = run(&path, &opts);
        println!(
            "| {w}x{h} H.264 | {}x{} | {} | {} | {:.2} | {:.2} | {:.0} | {:.0} |",
            g.width,
            g.height,
            r.frames,
            r.kept,
            r.mask_s,
            r.pass_s,
            r.frames as f64 / r.decode_only_s,
            r.frames as f64 / (r.mask_s + r.pass_s)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
