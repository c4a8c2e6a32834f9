//! Mapper benchmark: endosfm's incremental mapper against pycolmap 4.2.1's on the same databases.
//!
//! `cargo run --release -p endosfm-bench --bin mapper [-- --python PATH] [--frames N]`
//!
//! For each synthetic forward-moving tube (pinhole and fisheye, exact ground truth), the problem
//! is written as a COLMAP database, mapped by endosfm (load + map) and by
//! `pycolmap.incremental_mapping` (init_max_forward_motion 1.0, init_min_tri_angle 8, fixed
//! intrinsics) on a copy, side by side. Prints registered frames, accuracy after alignment
//! (median rotation error, ATE as % of the path) and wall times with their ratio.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result};
use endosfm_colmap::Database;
use endosfm_sfm::input::MapperInput;
use endosfm_sfm::mapper::{
    eval::align_to_ground_truth, IncrementalMapper, MapperOptions, NoProgress,
};
use endosfm_sfm::tube::{generate, TubeSpec};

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

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let mut python: Option<PathBuf> = None;
    let mut frames = 40usize;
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
            other => anyhow::bail!("unknown argument {other}"),
        }
        i += 1;
    }
    let python = python.or_else(|| {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.endosfm/venv/bin/python");
        p.exists().then_some(p)
    });
    let work = std::env::temp_dir().join(format!("endosfm-bench-mapper-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    println!("| scene | frames | endosfm registered | pycolmap registered | median rot err (deg) | ATE (% path) | endosfm s | pycolmap s | ratio |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, fisheye) in [("tube-pinhole", false), ("tube-fisheye", true)] {
        let spec = TubeSpec {
            num_frames: frames,
            fisheye,
            seed: 3,
            ..Default::default()
        };
        let problem = generate(&spec);
        let db_path = work.join(format!("{name}.db"));
        let _ = std::fs::remove_file(&db_path);
        problem.write_database(&db_path)?;
        let t = Instant::now();
        let db = Database::open_read_only(&db_path)?;
        let input = MapperInput::from_database(&db, 15)?;
        let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
        let ours_s = t.elapsed().as_secs_f64();
        eprintln!("{name}: {:?}", out.stats);
        let ours = out.segments.first().map_or(0, |s| s.images.len());
        let (rot, ate_pct) = out
            .segments
            .first()
            .and_then(|s| align_to_ground_truth(s, &problem.poses))
            .map_or((f64::NAN, f64::NAN), |(r, a, p)| (r, 100.0 * a / p));
        let (theirs, theirs_s) = match &python {
            Some(py) => {
                let copy = work.join(format!("{name}-pycolmap.db"));
                std::fs::copy(&db_path, &copy)?;
                let o = Command::new(py)
                    .arg("-c")
                    .arg(PYCOLMAP_MAP)
                    .arg(&copy)
                    .arg(work.join(format!("{name}-pycolmap")))
                    .output()?;
                let text = String::from_utf8_lossy(&o.stdout);
                let v: serde_json::Value =
                    serde_json::from_str(text.lines().last().unwrap_or("{}"))
                        .unwrap_or(serde_json::Value::Null);
                (
                    v["registered"][0]
                        .as_u64()
                        .map_or("-".into(), |n| n.to_string()),
                    v["time_s"].as_f64().unwrap_or(f64::NAN),
                )
            }
            None => ("-".to_string(), f64::NAN),
        };
        println!(
            "| {name} | {frames} | {ours} | {theirs} | {rot:.4} | {ate_pct:.4} | {ours_s:.2} | {theirs_s:.2} | {:.2} |",
            ours_s / theirs_s
        );
    }
    let _ = std::fs::remove_dir_all(&work);
    Ok(())
}
