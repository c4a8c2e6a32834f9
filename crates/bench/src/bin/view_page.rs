//! The run page (`endosfm view`) of a big synthetic run, opened in headless chromium.
//!
//! Writes a run folder with one COLMAP model of `--frames` registered images along a tube and
//! `--points` points on its wall (2-4 observations each), a frames.csv of the decoded frames (the
//! registered ones plus one dropped for every five, with the mapper's status columns), a
//! summary.json and 300 synthetic thumbnails; builds its page with endosfm-eval's `report_page`
//! and loads it `--runs` times in headless chromium (`--dump-dom`, no virtual time). Prints the
//! page size, the time to build it, and per load: chromium's wall time, the same for an empty page
//! (start-up), and what the page measured itself: `ready` (performance.now() when the script has
//! parsed the data and drawn the model and the timeline: navigation start to interactive), the
//! first render, a redraw after a rotation (mean of 5) and the time to parse and draw "all points".
//!
//!   cargo build --release -p endosfm-bench --bin view_page
//!   target/release/view_page [--frames 2000] [--points 500000] [--runs 3] [--out DIR]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, Context};
use endosfm_colmap::{ModelFormat, Point2D, Point3D, Reconstruction, TrackElement};
use endosfm_eval::report_page::{self, PageOptions};
use endosfm_geometry::{Camera, Rigid3};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

struct Opts {
    frames: usize,
    points: usize,
    runs: usize,
    out: PathBuf,
    chromium: String,
}

fn parse() -> anyhow::Result<Opts> {
    let mut o = Opts {
        frames: 2000,
        points: 500_000,
        runs: 3,
        out: PathBuf::from("target/view_page_bench"),
        chromium: std::env::var("ENDOSFM_CHROMIUM").unwrap_or_else(|_| "chromium".into()),
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--frames" => o.frames = val()?.parse()?,
            "--points" => o.points = val()?.parse()?,
            "--runs" => o.runs = val()?.parse()?,
            "--out" => o.out = PathBuf::from(val()?),
            "--chromium" => o.chromium = val()?,
            "--help" | "-h" => {
                println!(
                    "view_page [--frames N] [--points N] [--runs N] [--out DIR] [--chromium PATH]"
                );
                std::process::exit(0);
            }
            _ => bail!("unknown argument {a}"),
        }
    }
    Ok(o)
}

/// The synthetic run folder: sparse/0, frames.csv, summary.json.
fn write_run(dir: &Path, frames: usize, points: usize) -> anyhow::Result<()> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (w, h) = (320u32, 256u32);
    let camera = Camera::from_params_str("PINHOLE", u64::from(w), u64::from(h), "200,200,160,128")?;
    let mut rec = Reconstruction::new();
    rec.add_camera(1, camera);
    let step = 0.05;
    // A gently curving path along z; the cameras look down it.
    let center = |i: f64| Vector3::new((i * 0.004).sin() * 2.0, (i * 0.003).cos() * 1.5, i * step);
    let mut points2d: Vec<Vec<Point2D>> = vec![Vec::new(); frames];
    let mut tracks = Vec::with_capacity(points);
    let mut xyzs = Vec::with_capacity(points);
    for _ in 0..points {
        let i = rng.random_range(0.0..frames as f64);
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let r = 1.0 + rng.random_range(-0.08..0.08);
        let c = center(i);
        let xyz = c + Vector3::new(r * a.cos(), r * a.sin(), rng.random_range(0.2..0.6));
        let nobs = rng.random_range(2..=4usize);
        let first = (i as usize).min(frames - nobs);
        let mut track = Vec::with_capacity(nobs);
        for j in first..first + nobs {
            track.push(TrackElement {
                image_id: j as u32 + 1,
                point2d_idx: points2d[j].len() as u32,
            });
            points2d[j].push(Point2D::new(
                rng.random_range(0.0..f64::from(w)),
                rng.random_range(0.0..f64::from(h)),
            ));
        }
        tracks.push(track);
        xyzs.push(xyz);
    }
    let names: Vec<String> = (0..frames)
        .map(|j| format!("frame_{:06}.png", decoded_index(j)))
        .collect();
    for (j, p2d) in points2d.into_iter().enumerate() {
        let id = j as u32 + 1;
        rec.add_image(endosfm_colmap::Image::new(id, 1, names[j].clone(), p2d))?;
        let c = center(j as f64);
        let rot = UnitQuaternion::identity();
        rec.register_image(id, Rigid3::new(rot, -(rot * c)))?;
    }
    for (k, (xyz, track)) in xyzs.into_iter().zip(tracks).enumerate() {
        let shade = (120.0 + 100.0 * ((k % 97) as f64 / 97.0)) as u8;
        rec.insert_point3d(
            k as u64 + 1,
            Point3D {
                xyz,
                color: [shade, (f64::from(shade) * 0.55) as u8, 70],
                error: rng.random_range(0.2..2.5),
                track,
            },
        )?;
    }
    let model = dir.join("sparse/0");
    std::fs::create_dir_all(&model)?;
    rec.write(&model, ModelFormat::Binary)?;

    // frames.csv: the registered frames and, after every fifth, one dropped as blurred.
    let mut csv = String::from(
        "index,timestamp_s,kept,reason,sharpness,sharpness_threshold,mean,saturated_fraction,motion,status,segment,inliers,reproj_error_px\n",
    );
    for j in 0..frames {
        let idx = decoded_index(j);
        let status = if j % 3 == 0 { "keyframe" } else { "localised" };
        csv += &format!(
            "{idx},{:.6},1,kept,210.0,120.0,150.0,0.001,3.2,{status},0,{},{:.3}\n",
            idx as f64 / 30.0,
            150 + j % 80,
            0.5 + (j % 7) as f64 * 0.1
        );
        if j % 5 == 4 {
            csv += &format!(
                "{},{:.6},0,blurred,60.0,120.0,150.0,0.001,,,,,\n",
                idx + 1,
                (idx + 1) as f64 / 30.0
            );
        }
    }
    std::fs::write(dir.join("frames.csv"), csv)?;
    let summary = serde_json::json!({
        "num_images": frames,
        "num_registered_images": frames,
        "num_verified_pairs": frames * 8,
        "stages": {"extract_s": 120.0, "match_s": 300.0, "refine_s": 90.0, "map_s": 600.0},
        "segments": [{"index": 0, "num_images": frames, "first_image": names[0],
            "last_image": names[frames - 1], "num_points": points,
            "num_observations": rec.num_observations(), "mean_track_length": rec.mean_track_length(),
            "mean_reprojection_error": 1.35}],
    });
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(())
}

/// Decoded frame index of the j-th registered frame (one dropped after every fifth).
fn decoded_index(j: usize) -> u64 {
    (j + j / 5) as u64
}

/// A synthetic frame: a shaded ring, different per frame.
fn frame_image(j: usize) -> endosfm_video::image::RgbImage {
    endosfm_video::image::RgbImage::from_fn(320, 256, |x, y| {
        let (dx, dy) = (x as f64 - 160.0, y as f64 - 128.0);
        let r = (dx * dx + dy * dy).sqrt();
        let v = (128.0 + 100.0 * ((r * 0.08) + j as f64 * 0.05).sin()) as u8;
        endosfm_video::image::Rgb([v, (f64::from(v) * 0.6) as u8, 60])
    })
}

fn body_data(dom: &str, name: &str) -> Option<String> {
    let start = dom.find("<body")?;
    let tag = &dom[start..start + dom[start..].find('>')?];
    let key = format!("data-{name}=\"");
    let at = tag.find(&key)? + key.len();
    Some(tag[at..at + tag[at..].find('"')?].to_string())
}

/// (stdout, seconds) of headless chromium dumping the DOM of `url`.
fn chromium(browser: &str, profile: &Path, url: &str) -> anyhow::Result<(String, f64)> {
    let t = Instant::now();
    let out = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--window-size=1280,900",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg("--dump-dom")
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .output()
        .with_context(|| format!("starting {browser}"))?;
    if !out.status.success() {
        bail!("{browser} failed ({})", out.status);
    }
    Ok((
        String::from_utf8_lossy(&out.stdout).into_owned(),
        t.elapsed().as_secs_f64(),
    ))
}

fn main() -> anyhow::Result<()> {
    let o = parse()?;
    let run = o.out.join("run");
    if run.exists() {
        std::fs::remove_dir_all(&run)?;
    }
    std::fs::create_dir_all(&run)?;
    let t = Instant::now();
    write_run(&run, o.frames, o.points)?;
    println!(
        "synthetic run: {} frames, {} points, written in {:.1} s",
        o.frames,
        o.points,
        t.elapsed().as_secs_f64()
    );
    let decoded = report_page::decoded_frames(&run)?;
    let thumbs = report_page::thumbnail_frames(&decoded, report_page::MAX_THUMBNAILS);
    let options = PageOptions {
        thumbnails: thumbs
            .iter()
            .map(|&f| (f, frame_image(f as usize)))
            .collect(),
        ..Default::default()
    };
    let page = run.join("report.html");
    let t = Instant::now();
    let info = report_page::write_page(&run, &page, &options)?;
    println!(
        "page: {:.1} MB ({} bytes), {} of {} points drawn at load, {} timeline entries, {} thumbnails, built in {:.1} s",
        info.bytes as f64 / 1e6,
        info.bytes,
        info.shown_points,
        info.total_points,
        info.timeline_entries,
        info.thumbnails,
        t.elapsed().as_secs_f64()
    );
    let empty = o.out.join("empty.html");
    std::fs::write(&empty, "<!DOCTYPE html><html><body></body></html>")?;
    let profile = o.out.join("chromium-profile");
    let abs = std::fs::canonicalize(&page)?;
    let url = format!("file://{}#bench", abs.display());
    let empty_url = format!("file://{}", std::fs::canonicalize(&empty)?.display());
    for k in 0..o.runs {
        let (_, empty_s) = chromium(&o.chromium, &profile, &empty_url)?;
        let (dom, s) = chromium(&o.chromium, &profile, &url)?;
        if let Some(e) = body_data(&dom, "errors") {
            bail!("the page's script failed: {e}");
        }
        let get = |n: &str| body_data(&dom, n).unwrap_or_else(|| "?".into());
        println!(
            "load {}: chromium {:.2} s (empty page {:.2} s); page: ready {} ms (first render {} ms), redraw {} ms, all {} points parsed and drawn in {} ms",
            k + 1,
            s,
            empty_s,
            get("ready-ms"),
            get("render-ms"),
            get("redraw-ms"),
            get("points-drawn"),
            get("all-points-ms"),
        );
    }
    Ok(())
}
