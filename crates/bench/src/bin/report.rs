//! The benchmark report: for each bundled scene, render it (cached), run `endosfm reconstruct` and
//! the COLMAP SIFT baseline (pycolmap 4.2.1, scripts/baseline/colmap_sift.py) on the same frames,
//! evaluate both against the exact ground truth, and write Markdown tables plus PNG figures
//! (trajectories, rotation-error CDFs, time per stage).
//!
//! ```sh
//! cargo build --release -p endosfm -p endosfm-bench
//! target/release/report --out out/bench [--scenes easy_pinhole,hard] [--frames 120] [--scale 1.0]
//! ```
//! Needs the test venv (`scripts/setup.sh --test`) for the baseline; without it only endosfm runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use endosfm_colmap::Reconstruction;
use endosfm_eval::figures::{self, Series, Style, Trajectory3, PALETTE};
use endosfm_eval::{
    compare, evaluate_ground_truth, load_segments, report, AlignOptions, GroundTruthReport, Segment,
};

struct Options {
    out: PathBuf,
    scenes: Vec<String>,
    frames: Option<usize>,
    scale: Option<f64>,
    overlap: usize,
    /// `endosfm reconstruct --preset` (unset: reconstruct's default).
    preset: Option<String>,
}

fn parse_args() -> Result<Options> {
    let mut o = Options {
        out: PathBuf::from("out/bench"),
        scenes: vec![
            "easy_pinhole".into(),
            "c3vd_fisheye".into(),
            "hard".into(),
            "long".into(),
        ],
        frames: None,
        scale: None,
        overlap: 10,
        preset: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--out" => o.out = value()?.into(),
            "--scenes" => o.scenes = value()?.split(',').map(str::to_string).collect(),
            "--frames" => o.frames = Some(value()?.parse()?),
            "--scale" => o.scale = Some(value()?.parse()?),
            "--overlap" => o.overlap = value()?.parse()?,
            "--preset" => o.preset = Some(value()?),
            "-h" | "--help" => {
                println!("report --out DIR [--scenes a,b] [--frames N] [--scale S] [--overlap N] [--preset fast|exhaustive]");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}"),
        }
    }
    Ok(o)
}

fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap_or_else(|_| ".".into())
}

/// `endosfm` next to this binary (same profile).
fn endosfm_exe() -> PathBuf {
    let me = std::env::current_exe().unwrap_or_default();
    me.with_file_name("endosfm")
}

fn run(cmd: &mut Command, what: &str) -> Result<f64> {
    eprintln!("[report] {what}: {cmd:?}");
    let t = Instant::now();
    let status = cmd.status().with_context(|| format!("starting {what}"))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(t.elapsed().as_secs_f64())
}

fn camera_of(scene_dir: &Path) -> Result<(String, String)> {
    let text = std::fs::read_to_string(scene_dir.join("gt/camera.json"))?;
    let v: serde_json::Value = serde_json::from_str(&text)?;
    let model = v["model"]
        .as_str()
        .context("camera.json: model")?
        .to_string();
    let params: Vec<String> = v["params"]
        .as_array()
        .context("camera.json: params")?
        .iter()
        .map(|p| format!("{}", p.as_f64().unwrap_or(f64::NAN)))
        .collect();
    Ok((model, params.join(",")))
}

/// Per-stage seconds from a run folder's summary.json (endosfm: `stages` object) or
/// timings.json (the COLMAP baseline: `timings` object), if any.
fn stage_times(run_dir: &Path) -> BTreeMap<String, f64> {
    let Some(text) = ["summary.json", "timings.json"]
        .iter()
        .find_map(|f| std::fs::read_to_string(run_dir.join(f)).ok())
    else {
        return BTreeMap::new();
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return BTreeMap::new();
    };
    let stages = v
        .get("stages")
        .or_else(|| v.get("timings"))
        .cloned()
        .unwrap_or_default();
    stages
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.trim_end_matches("_s").to_string(), v.as_f64()?)))
                .collect()
        })
        .unwrap_or_default()
}

struct SceneResult {
    name: String,
    ours: Option<GroundTruthReport>,
    colmap: Option<GroundTruthReport>,
    ours_time: BTreeMap<String, f64>,
    colmap_time: BTreeMap<String, f64>,
    comparison: Option<String>,
    /// endosfm's mapper on a copy of COLMAP's own SIFT database, and its mapping seconds.
    ours_on_sift: Option<(GroundTruthReport, f64)>,
    /// Frames both pipelines were given (the images of endosfm's database).
    frames: usize,
}

fn aligned_centres(
    segments: &[Segment],
    truth: &Reconstruction,
    options: &AlignOptions,
) -> Vec<Vec<nalgebra::Vector3<f64>>> {
    segments
        .iter()
        .filter_map(|s| {
            let pairs = endosfm_eval::shared_pose_pairs(&s.model, truth);
            let t = endosfm_eval::trajectory_errors(&pairs, options)?;
            Some(
                pairs
                    .iter()
                    .map(|p| t.sim3.transform_pose(&p.estimate).center())
                    .collect(),
            )
        })
        .collect()
}

fn scene(o: &Options, name: &str, python: Option<&Path>) -> Result<SceneResult> {
    let dir = o.out.join(name);
    let scene_dir = dir.join("scene");
    if !scene_dir.join("summary.json").is_file() {
        render_scene(o, name, &scene_dir)?;
    }
    let (model, params) = camera_of(&scene_dir)?;
    let camera = [model.as_str(), params.as_str()];
    let truth = endosfm_eval::load_ground_truth(&scene_dir)?;
    let options = AlignOptions::default();

    let ours_dir = dir.join("endosfm");
    let mut cmd = Command::new(endosfm_exe());
    cmd.args(["-q", "reconstruct"])
        .arg(scene_dir.join("video.mp4"))
        .arg("--out")
        .arg(&ours_dir)
        .args([
            "--camera",
            &model,
            "--camera-params",
            &params,
            "--overlap",
            &o.overlap.to_string(),
        ]);
    if let Some(p) = &o.preset {
        cmd.args(["--preset", p]);
    }
    let ours_wall = run(&mut cmd, "endosfm reconstruct")?;
    let mut ours_time = stage_times(&ours_dir);
    ours_time.insert("total".into(), ours_wall);
    let ours_segments = load_segments(&ours_dir).unwrap_or_default();
    let frames = endosfm_colmap::Database::open_read_only(ours_dir.join("database.db"))?
        .images()?
        .len();
    let ours = Some(evaluate_ground_truth(&ours_segments, &truth, &options));

    let baseline = match python {
        Some(py) => Some(colmap_baseline(
            o,
            py,
            &dir,
            &scene_dir,
            camera,
            &ours_segments,
            &truth,
        )?),
        None => None,
    };
    let colmap_segments = baseline.as_ref().map_or(&[][..], |b| &b.segments);
    let colmap_time = baseline
        .as_ref()
        .map(|b| b.time.clone())
        .unwrap_or_default();
    let colmap = baseline.as_ref().map(|b| b.report.clone());

    let fig = o.out.join("figures");
    std::fs::create_dir_all(&fig)?;
    trajectory_figure(&fig, name, &truth, &ours_segments, colmap_segments)?;
    rotation_cdf_figure(&fig, name, &ours, &colmap)?;
    time_figure(&fig, name, &ours_time, &colmap_time)?;
    let (comparison, ours_on_sift) = match baseline {
        Some(b) => (Some(b.comparison), Some(b.ours_on_sift)),
        None => (None, None),
    };
    Ok(SceneResult {
        name: name.into(),
        ours,
        colmap,
        ours_time,
        colmap_time,
        comparison,
        ours_on_sift,
        frames,
    })
}

/// `endosfm scene render` of the bundled scene `name` into `scene_dir`.
fn render_scene(o: &Options, name: &str, scene_dir: &Path) -> Result<()> {
    let mut cmd = Command::new(endosfm_exe());
    cmd.args(["-q", "scene", "render"])
        .arg(workspace_root().join(format!("scenes/{name}.toml")))
        .arg("--out")
        .arg(scene_dir);
    if let Some(n) = o.frames {
        cmd.args(["--frames", &n.to_string()]);
    }
    if let Some(s) = o.scale {
        cmd.args(["--scale", &s.to_string()]);
    }
    run(&mut cmd, "render")?;
    Ok(())
}

/// What the COLMAP SIFT baseline gave on one scene.
struct Baseline {
    segments: Vec<Segment>,
    report: GroundTruthReport,
    /// Per-stage seconds and "total".
    time: BTreeMap<String, f64>,
    /// The endosfm-vs-COLMAP comparison table.
    comparison: String,
    /// endosfm's mapper on COLMAP's SIFT database, and its wall time.
    ours_on_sift: (GroundTruthReport, f64),
}

/// COLMAP's SIFT pipeline (`python` running scripts/baseline/colmap_sift.py) on the frames
/// endosfm kept, compared with endosfm's segments; then endosfm's mapper on its database.
fn colmap_baseline(
    o: &Options,
    python: &Path,
    dir: &Path,
    scene_dir: &Path,
    [model, params]: [&str; 2],
    ours_segments: &[Segment],
    truth: &Reconstruction,
) -> Result<Baseline> {
    let options = AlignOptions::default();
    // The same frames endosfm kept: link them into a folder of their own.
    let frames = dir.join("colmap_frames");
    let _ = std::fs::remove_dir_all(&frames);
    std::fs::create_dir_all(&frames)?;
    let db = endosfm_colmap::Database::open_read_only(dir.join("endosfm").join("database.db"))?;
    for image in db.images()? {
        let src = scene_dir.join("images").join(&image.name);
        std::os::unix::fs::symlink(src.canonicalize()?, frames.join(&image.name))?;
    }
    let colmap_dir = dir.join("colmap");
    let mut cmd = Command::new(python);
    cmd.arg(workspace_root().join("scripts/baseline/colmap_sift.py"))
        .arg("--images")
        .arg(&frames)
        .arg("--out")
        .arg(&colmap_dir)
        .args([
            "--camera",
            model,
            "--camera-params",
            params,
            "--overlap",
            &o.overlap.to_string(),
        ])
        .stdout(std::process::Stdio::null());
    let wall = run(&mut cmd, "COLMAP SIFT baseline")?;
    let mut time = stage_times(&colmap_dir);
    time.insert("total".into(), wall);
    let segments = load_segments(&colmap_dir).unwrap_or_default();
    let report = evaluate_ground_truth(&segments, truth, &options);
    let c = compare(ours_segments, &segments, &options);
    let comparison = report::comparison_table(&c, "endosfm", "colmap");

    // The mapper alone on COLMAP's SIFT database (a copy: map writes nothing to it, but the
    // baseline's folder stays as COLMAP left it).
    let sift_dir = dir.join("endosfm_on_sift");
    let _ = std::fs::remove_dir_all(&sift_dir);
    std::fs::create_dir_all(&sift_dir)?;
    let sift_db = sift_dir.join("database.db");
    std::fs::copy(colmap_dir.join("database.db"), &sift_db)?;
    let mut cmd = Command::new(endosfm_exe());
    cmd.args(["-q", "map", "--database"])
        .arg(&sift_db)
        .arg("--out")
        .arg(&sift_dir);
    let wall = run(&mut cmd, "endosfm map on COLMAP's SIFT database")?;
    let on_sift = load_segments(&sift_dir).unwrap_or_default();
    Ok(Baseline {
        segments,
        report,
        time,
        comparison,
        ours_on_sift: (evaluate_ground_truth(&on_sift, truth, &options), wall),
    })
}

/// figures/NAME_trajectory.png: the ground-truth camera centres and each segment's, aligned.
fn trajectory_figure(
    fig: &Path,
    name: &str,
    truth: &Reconstruction,
    ours_segments: &[Segment],
    colmap_segments: &[Segment],
) -> Result<()> {
    let options = AlignOptions::default();
    let gt_centres: Vec<_> = endosfm_eval::registered_names(truth)
        .iter()
        .filter_map(|n| {
            truth
                .images()
                .values()
                .find(|i| &i.name == n)?
                .projection_center()
        })
        .collect();
    let mut trajectories = vec![Trajectory3 {
        label: "ground truth".into(),
        color: PALETTE[0],
        points: gt_centres,
    }];
    for (k, c) in aligned_centres(ours_segments, truth, &options)
        .into_iter()
        .enumerate()
    {
        trajectories.push(Trajectory3 {
            label: format!("endosfm {k}"),
            color: PALETTE[1 + k % 3],
            points: c,
        });
    }
    for (k, c) in aligned_centres(colmap_segments, truth, &options)
        .into_iter()
        .enumerate()
    {
        trajectories.push(Trajectory3 {
            label: format!("COLMAP {k}"),
            color: PALETTE[4 + k % 4],
            points: c,
        });
    }
    figures::trajectory_views(
        &format!("{name}: camera centres (Sim3-aligned per segment)"),
        &trajectories,
        1200,
        520,
    )
    .save(&fig.join(format!("{name}_trajectory.png")))?;
    Ok(())
}

/// figures/NAME_rotation_cdf.png: the rotation errors of both methods.
fn rotation_cdf_figure(
    fig: &Path,
    name: &str,
    ours: &Option<GroundTruthReport>,
    colmap: &Option<GroundTruthReport>,
) -> Result<()> {
    let mut cdfs = Vec::new();
    for (label, color, r) in [
        ("endosfm", PALETTE[1], ours),
        ("COLMAP SIFT", PALETTE[4], colmap),
    ] {
        if let Some(r) = r {
            let errs: Vec<f64> = r
                .segments
                .iter()
                .filter_map(|s| s.trajectory.as_ref())
                .flat_map(|t| t.rotation_errors_deg.clone())
                .collect();
            cdfs.push(Series {
                label: label.into(),
                color,
                style: Style::Line,
                points: figures::cdf(&errs),
            });
        }
    }
    figures::plot(
        &format!("{name}: rotation error CDF"),
        "rotation error (deg)",
        "fraction",
        &cdfs,
        700,
        450,
    )
    .save(&fig.join(format!("{name}_rotation_cdf.png")))?;
    Ok(())
}

/// figures/NAME_time.png: seconds per stage of both methods.
fn time_figure(
    fig: &Path,
    name: &str,
    ours_time: &BTreeMap<String, f64>,
    colmap_time: &BTreeMap<String, f64>,
) -> Result<()> {
    let stages: Vec<String> = ours_time
        .keys()
        .chain(colmap_time.keys())
        .cloned()
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let values = |m: &BTreeMap<String, f64>| {
        stages
            .iter()
            .map(|s| m.get(s).copied().unwrap_or(f64::NAN))
            .collect::<Vec<_>>()
    };
    figures::bar_chart(
        &format!("{name}: seconds per stage"),
        "s",
        &stages,
        &[
            ("endosfm".into(), PALETTE[1], values(ours_time)),
            ("COLMAP".into(), PALETTE[4], values(colmap_time)),
        ],
        800,
        420,
    )
    .save(&fig.join(format!("{name}_time.png")))?;
    Ok(())
}

fn row(label: &str, r: &GroundTruthReport) -> String {
    let best = r.segments.iter().max_by_key(|s| s.frames);
    let t = best.and_then(|s| s.trajectory.as_ref());
    let med = best.and_then(|s| s.rotation_error_percentiles_deg.get(4).copied());
    format!(
        "| {label} | {}/{} ({:.1}%) | {} ({:.1}%) | {} | {} | {} | {} |",
        r.registered_frames,
        r.ground_truth_frames,
        100.0 * r.registered_fraction,
        r.largest_segment_frames,
        100.0 * r.largest_segment_fraction,
        r.segments.len(),
        t.map_or("-".into(), |t| format!(
            "{:.3}",
            100.0 * t.ate_fraction_of_path
        )),
        med.map_or("-".into(), |m| format!("{m:.3}")),
        t.map_or("-".into(), |t| format!("{:.3}", t.rot_mean_deg)),
    )
}

fn main() -> Result<()> {
    let o = parse_args()?;
    std::fs::create_dir_all(&o.out)?;
    let root = workspace_root();
    let venv = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or(root.join(".endosfm/venv/bin/python"));
    let python = venv.is_file().then_some(venv.as_path());
    if python.is_none() {
        eprintln!("[report] no test venv ({}): the COLMAP baseline is skipped; run scripts/setup.sh --test", venv.display());
    }
    let mut md = String::new();
    md.push_str(&format!(
        "Generated by `target/release/report --out {}` on {} ({} cores), with {}; working tree at commit {}.\n\n",
        o.out.display(),
        std::env::var("ENDOSFM_MACHINE").unwrap_or_else(|_| "this machine".into()),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
        // The binaries' own commit (build.rs) can differ from the tree's: name both.
        Command::new(endosfm_exe())
            .arg("--version")
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_else(|| "endosfm (version unknown)".into()),
        Command::new("git")
            .args(["rev-parse", "--short", "HEAD"])
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default(),
    ));
    md.push_str("| scene / method | registered | largest segment | segments | ATE % path (largest) | rot err p50 ° | ROT ° (RPE) |\n|---|---|---|---|---|---|---|\n");
    let mut details = String::new();
    for name in &o.scenes {
        match scene(&o, name, python) {
            Ok(r) => {
                if let Some(g) = &r.ours {
                    md.push_str(&row(&format!("{} / endosfm", r.name), g));
                    md.push('\n');
                }
                if let Some(g) = &r.colmap {
                    md.push_str(&row(&format!("{} / COLMAP SIFT", r.name), g));
                    md.push('\n');
                }
                if let Some((g, _)) = &r.ours_on_sift {
                    md.push_str(&row(
                        &format!("{} / endosfm mapper on COLMAP's SIFT database", r.name),
                        g,
                    ));
                    md.push('\n');
                }
                let fmt = |m: &BTreeMap<String, f64>| {
                    m.iter()
                        .map(|(k, v)| format!("{k} {v:.1} s"))
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                details.push_str(&format!(
                    "\n### {}\n\nendosfm: {}\n\nCOLMAP: {}\n",
                    r.name,
                    fmt(&r.ours_time),
                    fmt(&r.colmap_time)
                ));
                if let (Some(a), Some(b)) = (r.ours_time.get("total"), r.colmap_time.get("total")) {
                    details.push_str(&format!(
                        "\nwall-time ratio endosfm / COLMAP: {:.2}; end to end on {} frames: endosfm {:.2} frames/s, COLMAP {:.2} frames/s\n",
                        a / b,
                        r.frames,
                        r.frames as f64 / a,
                        r.frames as f64 / b
                    ));
                } else if let Some(a) = r.ours_time.get("total") {
                    details.push_str(&format!(
                        "\nend to end on {} frames: endosfm {:.2} frames/s\n",
                        r.frames,
                        r.frames as f64 / a
                    ));
                }
                if let (Some((_, ours)), Some(theirs)) = (&r.ours_on_sift, r.colmap_time.get("map"))
                {
                    details.push_str(&format!(
                        "\nCOLMAP's SIFT database: endosfm map {ours:.1} s (process wall), COLMAP's mapper {theirs:.1} s, ratio {:.2}\n",
                        ours / theirs
                    ));
                }
                if let Some(c) = &r.comparison {
                    details.push_str(&format!("\n```\n{c}```\n"));
                }
                details.push_str(&format!("\n![trajectory](figures/{0}_trajectory.png) ![rotation CDF](figures/{0}_rotation_cdf.png) ![time](figures/{0}_time.png)\n", r.name));
            }
            Err(e) => {
                eprintln!("[report] {name}: {e:#}");
                md.push_str(&format!("| {name} | failed: {e} | | | | | |\n"));
            }
        }
    }
    md.push_str(&details);
    std::fs::write(o.out.join("report.md"), &md)?;
    println!("{md}");
    Ok(())
}
