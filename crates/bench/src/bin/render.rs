//! Scene rendering benchmark and realism statistics.
//!
//! `cargo run --release -p endosfm-bench --bin render -- [speed|realism|real DIR...]`
//! - `speed`: seconds per 640x640 frame (easy_pinhole rescaled to 640x640; single sample, and the
//!   hard scene's 5-sub-frame motion blur at 640x640), plus scene set-up (mesh + BVH) time.
//! - `realism [FRAMES]`: renders the first FRAMES (default 60) frames of every bundled scene into a
//!   temporary directory and prints their statistics (saturation, textured frames, flow vs speed).
//! - `window NAME START COUNT`: the same statistics for a stretch of one scene.
//! - `real DIR...`: image statistics of real or reference frames (PNG/JPEG) for docs/SCENES.md.

use std::time::Instant;

use endosfm_scenes::realism::{image_stats, ImageStats};
use endosfm_scenes::{render_scene, RenderOptions, Renderer, Scene, SceneSpec, BUNDLED};

/// CPU time of this process (user + system, seconds) from /proc (Linux), to report the cost
/// independently of other load on the machine.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of /proc/PID/stat (utime, stime), at 100 ticks per second.
    (ticks(11) + ticks(12)) / 100.0
}

fn speed() -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    for (name, target_w) in [
        ("easy_pinhole", 640.0),
        ("hard", 640.0),
        ("c3vd_fisheye", 800.0),
    ] {
        let spec = SceneSpec::load(name)?;
        let scale = target_w / (spec.camera.width as f64 * spec.camera.scale);
        let t0 = Instant::now();
        let scene = Scene::new(spec, scale)?;
        let setup = t0.elapsed().as_secs_f64();
        let mut r = Renderer::new(&scene);
        r.render(0); // warm-up
        let n = 5;
        let t1 = Instant::now();
        let c1 = cpu_seconds();
        for k in 1..=n {
            r.render(k * 10);
        }
        let per = t1.elapsed().as_secs_f64() / n as f64;
        let cpu = (cpu_seconds() - c1) / n as f64;
        println!(
            "{name}: {}x{} {} sub-frame(s): {:.3} s/frame wall ({} threads), {:.3} CPU-s/frame, set-up {:.2} s",
            scene.camera.width, scene.camera.height, scene.spec.sensor.blur_subframes, per, threads, cpu, setup
        );
    }
    Ok(())
}

fn realism(frames: usize) -> anyhow::Result<()> {
    for b in BUNDLED {
        let spec = SceneSpec::load(b.name)?;
        let dir = std::env::temp_dir().join(format!(
            "endosfm-bench-render-{}-{}",
            std::process::id(),
            b.name
        ));
        let opts = RenderOptions {
            out: dir.clone(),
            frames: Some(frames),
            scale: 1.0,
            video: false,
            mesh: false,
        };
        let s = render_scene(spec, &opts, &|_| {})?;
        std::fs::remove_dir_all(&dir)?;
        let st = &s.stats;
        println!(
            "{}: {} frames {}x{}, {:.3} s/frame; saturated {:.2}%, highlight mask {:.2}%, textured frames {:.0}%, GT flow {:.2} px/frame, LK flow {:.2} px/frame (median error {:.2} px), speed intended {:.3} / actual {:.3} mm/frame, mean luma {:.1}, gradient p50 {:.2} p90 {:.2}, GT points {} (mean track {:.1})",
            b.name, s.frames, s.width, s.height, s.seconds_per_frame,
            100.0 * st.saturated_fraction, 100.0 * st.specular_mask_fraction, 100.0 * st.textured_frame_fraction,
            st.gt_flow_px, st.measured_flow_px, st.flow_error_median_px, st.intended_speed_mm_per_frame,
            st.actual_speed_mm_per_frame, st.mean_luma, st.gradient_p50, st.gradient_p90, s.points3d, s.mean_track_length
        );
    }
    Ok(())
}

/// Statistics of frames START..START+COUNT of one scene (fresh auto-exposure at START), to show
/// where tracking should break (e.g. the long scene's wall-facing and blur stretches).
fn window(name: &str, start: usize, count: usize) -> anyhow::Result<()> {
    let scene = Scene::new(SceneSpec::load(name)?, 1.0)?;
    let mut r = Renderer::new(&scene);
    let mut acc = endosfm_scenes::realism::SequenceAccumulator::new(&scene);
    for k in start..start + count {
        let f = r.render(k);
        acc.add(&scene, &f);
    }
    let st = acc.finish();
    println!(
        "{name} frames {start}..{}: saturated {:.2}%, highlight mask {:.2}%, textured frames {:.0}%, GT flow {:.2} px/frame, LK flow {:.2} px/frame (median error {:.2} px), mean luma {:.1}, gradient p50 {:.2} p90 {:.2}",
        start + count, 100.0 * st.saturated_fraction, 100.0 * st.specular_mask_fraction, 100.0 * st.textured_frame_fraction,
        st.gt_flow_px, st.measured_flow_px, st.flow_error_median_px, st.mean_luma, st.gradient_p50, st.gradient_p90
    );
    Ok(())
}

fn print_stats(label: &str, v: &[ImageStats]) {
    let n = v.len().max(1) as f64;
    let mean = |f: &dyn Fn(&ImageStats) -> f64| v.iter().map(f).sum::<f64>() / n;
    let hist: Vec<String> = (0..8)
        .map(|k| format!("{:.3}", mean(&|s| s.histogram[k])))
        .collect();
    println!(
        "{label}: {} images, mean luma {:.1}, histogram(8 bins of 32) [{}], saturated {:.2}%, specular-like {:.2}%, gradient p50 {:.2} p90 {:.2} p99 {:.2}",
        v.len(), mean(&|s| s.mean_luma), hist.join(", "), 100.0 * mean(&|s| s.saturated_fraction),
        100.0 * mean(&|s| s.specular_fraction), mean(&|s| s.gradient_p50), mean(&|s| s.gradient_p90), mean(&|s| s.gradient_p99)
    );
}

fn real(dirs: &[String]) -> anyhow::Result<()> {
    for d in dirs {
        let mut paths: Vec<_> = std::fs::read_dir(d)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        paths.sort();
        let mut stats = Vec::new();
        for p in paths {
            let Ok(rgb) = endosfm_scenes::realism::load_rgb8(&p) else {
                continue;
            };
            // Exclude the black border / outside-the-circle pixels like the renderer's mask does.
            let mask: Vec<bool> = rgb
                .pixels()
                .map(|p| p.0.iter().map(|&c| c as u32).sum::<u32>() > 15)
                .collect();
            stats.push(image_stats(&rgb, Some(&mask)));
        }
        print_stats(d, &stats);
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        None | Some("speed") => speed(),
        Some("realism") => realism(args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(60)),
        Some("real") => real(&args[1..]),
        Some("window") if args.len() == 4 => window(&args[1], args[2].parse()?, args[3].parse()?),
        Some(other) => {
            anyhow::bail!("unknown mode '{other}' (speed | realism [FRAMES] | real DIR...)")
        }
    }
}
