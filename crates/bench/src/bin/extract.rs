//! Feature extraction throughput: the network alone, post-processing alone, and the whole
//! `endosfm extract` pipeline (ffmpeg decode + inference + post-processing + COLMAP database
//! writes, decode overlapped on its own thread), against COLMAP's SIFT extraction (pycolmap,
//! CPU) on the same frames in the same run.
//!
//! Usage: cargo run --release -p endosfm-bench --bin extract -- [--threads N] [--frames N] [--model NAME|FILE]
//! Needs ONNX Runtime (scripts/setup.sh) and ffmpeg; pycolmap from .endosfm/venv (or $ENDOSFM_PYTHON) for the ratio.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use endosfm_controllers::extract::{extract_to_database, ExtractJob};
use endosfm_features::{
    open_extractor, resolve_model, ExtractorOptions, GrayFrame, MaskOptions, SessionOptions,
};
use endosfm_progress::NoProgress;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// A textured synthetic clip: ffmpeg's moving test pattern with temporal noise, an endoscope-like
/// black outside of a circle.
fn make_video(path: &Path, w: u32, h: u32, frames: u32) -> Result<()> {
    let r = w.min(h) as f64 * 0.5;
    let filter = format!(
        "testsrc2=size={w}x{h}:rate=25,noise=alls=30:allf=t,format=gray,geq=lum='if(lte(hypot(X-{cx},Y-{cy}),{r}),lum(X,Y),0)'",
        cx = w / 2,
        cy = h / 2
    );
    let st = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            &filter,
            "-frames:v",
            &frames.to_string(),
        ])
        .args([
            "-c:v", "libx264", "-preset", "veryfast", "-crf", "18", "-pix_fmt", "yuv420p",
        ])
        .arg(path)
        .status()
        .context("running ffmpeg")?;
    if !st.success() {
        bail!("ffmpeg failed to make the test clip");
    }
    Ok(())
}

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ENDOSFM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let exe = std::env::current_exe().ok()?;
    exe.ancestors()
        .map(|a| a.join(".endosfm/venv/bin/python"))
        .find(|p| p.is_file())
}

fn colmap_sift_seconds(
    frames_dir: &Path,
    work: &Path,
    threads: usize,
) -> Result<Option<(f64, f64)>> {
    let Some(py) = python() else { return Ok(None) };
    let db = work.join(format!(
        "sift_{}.db",
        frames_dir.file_name().unwrap().to_string_lossy()
    ));
    let script = format!(
        "import pycolmap, time, sqlite3\n\
         o = pycolmap.FeatureExtractionOptions(); o.num_threads = {threads}; o.use_gpu = False\n\
         t = time.time()\n\
         pycolmap.extract_features({db:?}, {img:?}, camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=o, device=pycolmap.Device.cpu)\n\
         dt = time.time() - t\n\
         c = sqlite3.connect({db:?}); n = c.execute('select avg(rows) from keypoints').fetchone()[0]\n\
         print(dt, n)\n",
        db = db.to_str().unwrap(),
        img = frames_dir.to_str().unwrap()
    );
    let out = Command::new(py).arg("-c").arg(script).output()?;
    if !out.status.success() {
        eprintln!("pycolmap failed: {}", String::from_utf8_lossy(&out.stderr));
        return Ok(None);
    }
    let s = String::from_utf8_lossy(&out.stdout);
    let v: Vec<f64> = s
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    Ok(v.get(0).copied().zip(v.get(1).copied()))
}

/// Time of each XFeat post-processing step on one frame's raw outputs (to stderr).
fn post_breakdown(model: &Path, frame: &GrayFrame<'_>, session: &SessionOptions) -> Result<()> {
    use endosfm_features::post;
    use endosfm_features::{xfeat_postprocess, XFeatExtractor};
    let mut x = XFeatExtractor::open(model, Default::default(), session)?;
    let raw = x.run_raw(frame)?;
    let (w, h) = (raw.width, raw.height);
    let (wc, hc) = (w / 8, h / 8);
    let reps = 20;
    let time = |f: &mut dyn FnMut()| {
        f();
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        t.elapsed().as_secs_f64() * 1e3 / reps as f64
    };
    let heat = post::cell_softmax_to_heatmap(&raw.keypoints, hc, wc);
    let t_soft = time(&mut || {
        std::hint::black_box(post::cell_softmax_to_heatmap(&raw.keypoints, hc, wc));
    });
    let cands = post::nms(&heat, w, h, 2, 0.05, w, h);
    let t_nms = time(&mut || {
        std::hint::black_box(post::nms(&heat, w, h, 2, 0.05, w, h));
    });
    let t_all = time(&mut || {
        let mut r = endosfm_features::XFeatRaw {
            width: w,
            height: h,
            feats: raw.feats.clone(),
            keypoints: raw.keypoints.clone(),
            heatmap: raw.heatmap.clone(),
        };
        std::hint::black_box(xfeat_postprocess(
            &mut r,
            frame,
            &MaskOptions::default(),
            &Default::default(),
        ));
    });
    eprintln!(
        "  {w}x{h} post-processing: softmax+depth-to-space {t_soft:.2} ms, NMS {t_nms:.2} ms ({} candidates), whole {t_all:.2} ms",
        cands.len()
    );
    Ok(())
}

/// SuperPoint's graph with deterministic pseudo-random weights (an LCG; He-scaled).
fn random_superpoint() -> Result<Vec<u8>> {
    use endosfm_features::{superpoint_graph, ConvParams, SUPERPOINT_LAYERS};
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let layers: Vec<ConvParams> = SUPERPOINT_LAYERS
        .iter()
        .map(|&(_, o, i, k)| {
            let a = (6.0 / (i * k * k) as f32).sqrt();
            ConvParams {
                weight: (0..o * i * k * k).map(|_| a * next()).collect(),
                bias: (0..o).map(|_| 0.01 * next()).collect(),
            }
        })
        .collect();
    superpoint_graph(&layers, "endosfm bench", &[]).map_err(anyhow::Error::msg)
}

/// A scratch directory removed at exit.
struct Work(PathBuf);

impl Work {
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Work {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = arg(&args, "--threads")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(2);
    let nframes: u32 = arg(&args, "--frames")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(100);
    let model_name = arg(&args, "--model").unwrap_or_else(|| "xfeat".into());
    let work0 =
        std::env::temp_dir().join(format!("endosfm-bench-extract-sp-{}", std::process::id()));
    // `--model superpoint-random`: a SuperPoint-shaped network with seeded random weights (speed
    // only; real SuperPoint weights cannot be shipped).
    let model = if model_name == "superpoint-random" {
        std::fs::create_dir_all(&work0)?;
        let p = work0.join("superpoint_random.onnx");
        std::fs::write(&p, random_superpoint()?)?;
        resolve_model(p.to_str().unwrap(), None)?
    } else {
        resolve_model(&model_name, None)?
    };
    let work =
        Work(std::env::temp_dir().join(format!("endosfm-bench-extract-{}", std::process::id())));
    std::fs::create_dir_all(work.path())?;
    let opts = ExtractorOptions {
        session: SessionOptions {
            intra_threads: threads,
            ort_lib: None,
            ..Default::default()
        },
        ..Default::default()
    };
    println!(
        "model {model_name} ({}), {threads} intra-op threads, {nframes} frames",
        model.path.display()
    );
    println!("| size | network ms/frame | post-processing ms/frame | keypoints/frame | pipeline frames/s (decode+extract+db) | COLMAP SIFT s/frame | ratio |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for &(w, h) in &[(640u32, 480u32), (960, 544)] {
        let video = work.path().join(format!("clip_{w}x{h}.mp4"));
        make_video(&video, w, h, nframes)?;
        // One decoded frame for the isolated timings.
        let frames_dir = work.path().join(format!("frames_{w}x{h}"));
        std::fs::create_dir_all(&frames_dir)?;
        let st = Command::new("ffmpeg")
            .args(["-v", "error", "-y", "-i"])
            .arg(&video)
            .args(["-pix_fmt", "gray"])
            .arg(frames_dir.join("f%04d.png"))
            .status()?;
        if !st.success() {
            bail!("ffmpeg could not write frames");
        }
        let first = endosfm_video::FrameSource::open(&frames_dir, &Default::default())?
            .next()
            .context("no frame decoded")??;
        let frame = GrayFrame::new(w as usize, h as usize, first.gray.as_raw())?;
        let mut ex = open_extractor(&model.path, model.architecture, &opts)?;
        for _ in 0..3 {
            ex.extract(&frame, &MaskOptions::default())?; // warm-up
        }
        let reps = 20;
        let t = Instant::now();
        let mut nk = 0;
        for _ in 0..reps {
            nk = ex.extract(&frame, &MaskOptions::default())?.len();
        }
        let total_ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        // Network alone, through the same session type.
        let net_ms = match model.architecture {
            endosfm_features::Architecture::XFeat => {
                let mut x = endosfm_features::XFeatExtractor::open(
                    &model.path,
                    Default::default(),
                    &opts.session,
                )?;
                x.run_raw(&frame)?;
                let t = Instant::now();
                for _ in 0..reps {
                    x.run_raw(&frame)?;
                }
                t.elapsed().as_secs_f64() * 1e3 / reps as f64
            }
            endosfm_features::Architecture::SuperPoint => {
                let mut x = endosfm_features::SuperPointExtractor::open(
                    &model.path,
                    Default::default(),
                    &opts.session,
                )?;
                x.run_raw(&frame)?;
                let t = Instant::now();
                for _ in 0..reps {
                    x.run_raw(&frame)?;
                }
                t.elapsed().as_secs_f64() * 1e3 / reps as f64
            }
        };
        if model.architecture == endosfm_features::Architecture::XFeat {
            post_breakdown(&model.path, &frame, &opts.session)?;
        }
        // The pipeline on the clip.
        let db = work.path().join(format!("db_{w}x{h}.db"));
        let job = ExtractJob {
            input: video.clone(),
            database: db,
            decode: Default::default(),
            camera_model: None,
            camera_params: None,
            camera_file: None,
            selection: None,
            frames_csv: None,
            mask: endosfm_controllers::extract::MaskSource::None,
            save_masks: None,
            max_gray: None,
            model: model.clone(),
            extractor: opts.clone(),
        };
        let s = extract_to_database(&job, &NoProgress)?;
        let fps = s.extracted as f64 / s.seconds;
        let sift = colmap_sift_seconds(&frames_dir, work.path(), threads)?;
        let (sift_s, ratio) = match sift {
            Some((secs, kp)) => {
                let per = secs / nframes as f64;
                (
                    format!("{per:.3} ({kp:.0} kpts)"),
                    format!("{:.1}x faster", per * fps),
                )
            }
            None => ("n/a (no pycolmap)".into(), "n/a".into()),
        };
        println!(
            "| {w}x{h} | {net_ms:.1} | {:.1} | {nk} | {fps:.1} | {sift_s} | {ratio} |",
            (total_ms - net_ms).max(0.0)
        );
    }
    let _ = std::fs::remove_dir_all(&work0);
    Ok(())
}
