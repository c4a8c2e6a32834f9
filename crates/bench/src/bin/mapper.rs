//! Mapper benchmark: endosfm's incremental mapper against pycolmap 4.2.1's on the same databases.
//!
//! `cargo run --release -p endosfm-bench --bin mapper [-- --python PATH] [--frames N] [--points-per-frame P]`
//! `cargo run --release -p endosfm-bench --bin mapper -- db DATABASE [--gt SCENE_DIR] [--python PATH]`
//!
//! Tubes (default): for each synthetic forward-moving tube (pinhole and fisheye, exact ground
//! truth), the problem is written as a COLMAP database, mapped by endosfm (load + map) and by
//! `pycolmap.incremental_mapping` (init_max_forward_motion 1.0, init_min_tri_angle 8, fixed
//! intrinsics) on a copy, side by side. Prints registered frames, accuracy after alignment
//! (median rotation error, ATE as % of the path) and wall times with their ratio.
//!
//! `db`: the same side-by-side run on copies of an existing database (e.g. one written by
//! `endosfm reconstruct`); with `--gt`, a rendered scene's directory, every segment is evaluated
//! against the scene's ground-truth model (`SCENE_DIR/sparse/0`, matched by image name). Also
//! prints endosfm's per-stage times and BA counters.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use endosfm_colmap::{Database, Reconstruction};
use endosfm_controllers::mapper_input::mapper_input;
use endosfm_eval::{pose_pairs_by_id, trajectory_errors, AlignOptions};
use endosfm_geometry::stats;
use endosfm_geometry::Rigid3;
use endosfm_progress::{NoProgress, Progress};
use endosfm_sfm::input::MapperInput;
use endosfm_sfm::mapper::{IncrementalMapper, MapperOptions, Segment};
use endosfm_sfm::tube::{generate, TubeSpec};

const USAGE: &str = "usage: mapper [--python PATH|none] [--frames N] [--points-per-frame P] [--tube pinhole|fisheye] [--save-db DIR]   (synthetic tubes, both unless --tube; --save-db keeps each tube's database as DIR/tube-KIND-N.db; P scales the points with the tube's length, default: 6000 points in all; RUST_LOG=endosfm_sfm=debug logs every BA)
       mapper db DATABASE [--gt SCENE_DIR] [--python PATH|none] [--options JSON_FILE]   (an existing database)";

const PYCOLMAP_MAP: &str = r#"
import json, sys, time, os, pycolmap
db, out = sys.argv[1], sys.argv[2]
os.makedirs(out, exist_ok=True)
o = pycolmap.IncrementalPipelineOptions()
o.mapper.init_max_forward_motion = 1.0
o.mapper.init_min_tri_angle = 8
o.ba_refine_focal_length = False
o.ba_refine_extra_params = False
o.ba_refine_principal_point = False
o.extract_colors = False
t = time.time()
recs = pycolmap.incremental_mapping(db, out, out, o)
dt = time.time() - t
print(json.dumps({"time_s": dt, "registered": sorted([r.num_reg_images() for r in recs.values()], reverse=True)}))
"#;

/// pycolmap's mapper on `db` (a copy: pycolmap writes to it); registered images per model
/// (largest first) and its wall time, or None without a Python.
fn run_pycolmap(python: Option<&Path>, db: &Path, out: &Path) -> Result<Option<(Vec<u64>, f64)>> {
    let Some(py) = python else {
        return Ok(None);
    };
    let o = Command::new(py)
        .arg("-c")
        .arg(PYCOLMAP_MAP)
        .arg(db)
        .arg(out)
        .output()?;
    let text = String::from_utf8_lossy(&o.stdout);
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or("{}"))
        .unwrap_or(serde_json::Value::Null);
    let Some(t) = v["time_s"].as_f64() else {
        anyhow::bail!(
            "pycolmap failed on {}: {}",
            db.display(),
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    };
    let regs = v["registered"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
        .unwrap_or_default();
    Ok(Some((regs, t)))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let mut python: Option<PathBuf> = None;
    let mut frames = 40usize;
    let mut points_per_frame: Option<usize> = None;
    let mut db_mode: Option<PathBuf> = None;
    let mut gt: Option<PathBuf> = None;
    let mut options_file: Option<PathBuf> = None;
    let mut tubes = vec![("tube-pinhole", false), ("tube-fisheye", true)];
    let mut save_db: Option<PathBuf> = None;
    let mut i = 1;
    while i < args.len() {
        match args[i].as_str() {
            "--python" => {
                python = args.get(i + 1).map(PathBuf::from);
                i += 1;
            }
            "--frames" => {
                frames = args
                    .get(i + 1)
                    .and_then(|s| s.parse().ok())
                    .context("--frames N")?;
                i += 1;
            }
            "--points-per-frame" => {
                points_per_frame = Some(
                    args.get(i + 1)
                        .and_then(|s| s.parse().ok())
                        .context("--points-per-frame P")?,
                );
                i += 1;
            }
            "--tube" => {
                let kind = args.get(i + 1).map(String::as_str);
                tubes.retain(|t| Some(t.0.trim_start_matches("tube-")) == kind);
                anyhow::ensure!(!tubes.is_empty(), "--tube pinhole|fisheye\n{USAGE}");
                i += 1;
            }
            "--save-db" => {
                save_db = Some(
                    args.get(i + 1)
                        .map(PathBuf::from)
                        .context("--save-db DIR")?,
                );
                i += 1;
            }
            "db" => {
                db_mode = Some(args.get(i + 1).map(PathBuf::from).context("db DATABASE")?);
                i += 1;
            }
            "--gt" => {
                gt = Some(
                    args.get(i + 1)
                        .map(PathBuf::from)
                        .context("--gt SCENE_DIR")?,
                );
                i += 1;
            }
            "--options" => {
                options_file = Some(
                    args.get(i + 1)
                        .map(PathBuf::from)
                        .context("--options JSON_FILE")?,
                );
                i += 1;
            }
            "--help" | "-h" => {
                println!("{USAGE}");
                return Ok(());
            }
            other => anyhow::bail!("unknown argument {other}\n{USAGE}"),
        }
        i += 1;
    }
    if std::env::var_os("RUST_LOG").is_some() {
        tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_writer(std::io::stderr)
            .init();
    }
    let python = python.or_else(|| {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.endosfm/venv/bin/python");
        p.exists().then_some(p)
    });
    // `--python none`: endosfm only (profiling).
    let python = python.filter(|p| p.as_os_str() != "none");
    let work = std::env::temp_dir().join(format!("endosfm-bench-mapper-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let result = match db_mode {
        Some(db) => bench_database(
            &db,
            gt.as_deref(),
            options_file.as_deref(),
            python.as_deref(),
            &work,
        ),
        None => bench_tubes(
            &tubes,
            frames,
            points_per_frame,
            python.as_deref(),
            &work,
            save_db.as_deref(),
        ),
    };
    let _ = std::fs::remove_dir_all(&work);
    result
}

/// Ground-truth poses by image id of `input`, from the scene's model, matched by image name.
/// (median rotation error in degrees, ATE RMSE, ground-truth path length) of a segment against
/// ground-truth poses, as `endosfm eval gt` measures them.
fn accuracy(segment: &Segment, truth: &BTreeMap<u32, Rigid3>) -> Option<(f64, f64, f64)> {
    let estimate: BTreeMap<u32, Rigid3> = segment
        .images
        .iter()
        .map(|(&id, image)| (id, image.cam_from_world))
        .collect();
    let t = trajectory_errors(
        &pose_pairs_by_id(&estimate, truth),
        &AlignOptions::default(),
    )?;
    let rot = stats::median(&t.rotation_errors_deg)?;
    Some((rot, t.ate_rmse, t.reference_path_length))
}

fn ground_truth(scene: &Path, input: &MapperInput) -> Result<BTreeMap<u32, Rigid3>> {
    let dir = scene.join("sparse/0");
    let model = Reconstruction::read(&dir)
        .with_context(|| format!("reading the ground-truth model {}", dir.display()))?;
    let by_name: BTreeMap<&str, Rigid3> = model
        .images()
        .values()
        .filter_map(|im| im.cam_from_world.map(|p| (im.name.as_str(), p)))
        .collect();
    Ok(input
        .images
        .iter()
        .filter_map(|(&id, im)| by_name.get(im.name.as_str()).map(|&p| (id, p)))
        .collect())
}

/// Wall time at every 100th registration (all segments together): the mapper's growth rate.
struct Windows {
    t0: Instant,
    marks: std::sync::Mutex<Vec<f64>>,
}

impl Progress for Windows {
    fn set_done(&self, registered: u64) {
        if registered % 100 == 0 {
            let mut marks = self.marks.lock().unwrap_or_else(|e| e.into_inner());
            marks.push(self.t0.elapsed().as_secs_f64());
        }
    }
}

/// FNV-1a over every segment's poses and points (bits, in id order): the same hash means the
/// same model.
fn model_hash(segments: &[endosfm_sfm::mapper::Segment]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    let mut eat = |x: u64| {
        for b in x.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
    };
    for s in segments {
        for (&id, im) in &s.images {
            eat(id as u64);
            for q in im.cam_from_world.qvec_wxyz() {
                eat(q.to_bits());
            }
            for t in im.cam_from_world.tvec() {
                eat(t.to_bits());
            }
        }
        for (&id, p) in &s.points {
            eat(id);
            for c in p.xyz.iter() {
                eat(c.to_bits());
            }
            eat(p.track.len() as u64);
        }
    }
    h
}

fn bench_database(
    db_path: &Path,
    gt: Option<&Path>,
    options_file: Option<&Path>,
    python: Option<&Path>,
    work: &Path,
) -> Result<()> {
    // Both mappers read private copies, so the given database is never modified.
    let ours_db = work.join("endosfm.db");
    let theirs_db = work.join("pycolmap.db");
    std::fs::copy(db_path, &ours_db).with_context(|| format!("copying {}", db_path.display()))?;
    std::fs::copy(db_path, &theirs_db)?;
    let t = Instant::now();
    let db = Database::open_read_only(&ours_db)?;
    let input = mapper_input(&db, 15)?;
    // The options of `endosfm map` (its --ba-global-ratio sets both global-BA ratios).
    let defaults = MapperOptions::default();
    let mut options = MapperOptions {
        ba_global_points_ratio: defaults.ba_global_images_ratio,
        ..defaults
    };
    if let Some(path) = options_file {
        // Given fields override (as `endosfm map --options`).
        let mut value = serde_json::to_value(&options)?;
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let over: serde_json::Value = serde_json::from_str(&text)?;
        if let (Some(base), Some(over)) = (value.as_object_mut(), over.as_object()) {
            for (k, v) in over {
                base.insert(k.clone(), v.clone());
            }
        }
        options = serde_json::from_value(value)?;
    }
    let windows = Windows {
        t0: Instant::now(),
        marks: Default::default(),
    };
    let out = IncrementalMapper::new(options).run(&input, &windows);
    let ours_s = t.elapsed().as_secs_f64();
    let marks = windows
        .marks
        .into_inner()
        .unwrap_or_else(|e| e.into_inner());
    let per100: Vec<String> = marks
        .iter()
        .enumerate()
        .map(|(k, &m)| format!("{:.1}", m - if k == 0 { 0.0 } else { marks[k - 1] }))
        .collect();
    println!(
        "endosfm wall per 100 registrations (s): [{}]",
        per100.join(", ")
    );
    println!("endosfm model hash: {:016x}", model_hash(&out.segments));
    let ours_cpu = cpu_seconds();
    let theirs = run_pycolmap(python, &theirs_db, &work.join("pycolmap"))?;
    let regs: Vec<usize> = out.segments.iter().map(|s| s.images.len()).collect();
    println!("database: {}", db_path.display());
    println!("endosfm stats: {}", serde_json::to_string(&out.stats)?);
    println!(
        "endosfm: {ours_s:.2} s wall ({ours_cpu:.2} CPU-s incl. start-up), registered per segment {regs:?}, points {:?}, observations {:?}",
        out.segments.iter().map(|s| s.points.len()).collect::<Vec<_>>(),
        out.segments.iter().map(|s| s.num_observations()).collect::<Vec<_>>()
    );
    if let Some(scene) = gt {
        let truth = ground_truth(scene, &input)?;
        for (k, s) in out.segments.iter().enumerate() {
            match accuracy(s, &truth) {
                Some((rot, ate, path)) => println!(
                    "segment {k}: {} images, median rot err {rot:.4} deg, ATE {:.4} % of path",
                    s.images.len(),
                    100.0 * ate / path
                ),
                None => println!("segment {k}: fewer than 3 images with ground truth"),
            }
        }
    }
    match theirs {
        Some((r, ts)) => println!(
            "pycolmap: {ts:.2} s wall, registered per model {r:?}; ratio endosfm/pycolmap {:.3}",
            ours_s / ts
        ),
        None => println!("pycolmap: not run (no Python with pycolmap)"),
    }
    Ok(())
}

/// CPU seconds (user + system) of this process so far, from /proc (NaN elsewhere).
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = stat.rsplit(')').next() else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    // SC_CLK_TCK is 100 on Linux.
    (ticks(11) + ticks(12)) / 100.0
}

fn bench_tubes(
    tubes: &[(&str, bool)],
    frames: usize,
    points_per_frame: Option<usize>,
    python: Option<&Path>,
    work: &Path,
    save_db: Option<&Path>,
) -> Result<()> {
    println!("| scene | frames | endosfm registered | pycolmap registered | median rot err (deg) | ATE (% path) | endosfm s | pycolmap s | ratio |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for &(name, fisheye) in tubes {
        let defaults = TubeSpec::default();
        let spec = TubeSpec {
            num_frames: frames,
            // The same density of wall points for every length, so times grow with the video only.
            num_points: points_per_frame.map_or(defaults.num_points, |p| p * frames),
            fisheye,
            seed: 3,
            ..defaults
        };
        let problem = generate(&spec);
        let db_path = work.join(format!("{name}.db"));
        let _ = std::fs::remove_file(&db_path);
        problem.write_database(&db_path)?;
        if let Some(dir) = save_db {
            std::fs::create_dir_all(dir)?;
            std::fs::copy(&db_path, dir.join(format!("{name}-{frames}.db")))?;
        }
        let t = Instant::now();
        let db = Database::open_read_only(&db_path)?;
        let input = mapper_input(&db, 15)?;
        let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
        let ours_s = t.elapsed().as_secs_f64();
        eprintln!("{name}: {:?}", out.stats);
        let ours = out.segments.first().map_or(0, |s| s.images.len());
        let (rot, ate_pct) = out
            .segments
            .first()
            .and_then(|s| accuracy(s, &problem.poses))
            .map_or((f64::NAN, f64::NAN), |(r, a, p)| (r, 100.0 * a / p));
        let copy = work.join(format!("{name}-pycolmap.db"));
        std::fs::copy(&db_path, &copy)?;
        let (theirs, theirs_s) =
            match run_pycolmap(python, &copy, &work.join(format!("{name}-pycolmap")))? {
                Some((r, t)) => (r.first().map_or("-".into(), |n| n.to_string()), t),
                None => ("-".to_string(), f64::NAN),
            };
        println!(
            "| {name} | {frames} | {ours} | {theirs} | {rot:.4} | {ate_pct:.4} | {ours_s:.2} | {theirs_s:.2} | {:.2} |",
            ours_s / theirs_s
        );
    }
    Ok(())
}
