//! `endosfm map` end to end: a synthetic forward-moving tube written through the colmap crate's
//! database writer, mapped by the CLI, read back, checked against ground truth and (when the
//! Python oracle is present) against pycolmap's incremental mapper on the same database.

use std::path::{Path, PathBuf};
use std::process::Command;

use endosfm_colmap::Reconstruction;
use endosfm_sfm::tube::{generate, TubeSpec};

mod common;

fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("ENDOSFM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(".endosfm/venv/bin/python");
    p.exists().then_some(p)
}

fn require_oracles() -> bool {
    std::env::var("ENDOSFM_REQUIRE_ORACLES").is_ok_and(|v| v == "1")
}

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
o.num_threads = int(sys.argv[3]) if len(sys.argv) > 3 else -1
t = time.time()
recs = pycolmap.incremental_mapping(db, out, out, o)
dt = time.time() - t
print(json.dumps({"time_s": dt, "registered": sorted([r.num_reg_images() for r in recs.values()], reverse=True)}))
"#;

#[test]
fn map_tube_database_and_compare_with_pycolmap() {
    let dir = tempfile::tempdir().unwrap();
    let spec = TubeSpec {
        num_frames: 16,
        num_points: 3000,
        ..Default::default()
    };
    let problem = generate(&spec);
    let db = dir.path().join("database.db");
    problem.write_database(&db).unwrap();
    let out = dir.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(["map", "--database"])
        .arg(&db)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    eprintln!("{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success());
    assert!(stdout.contains("segment 0: 16 frames"));
    for f in ["cameras.bin", "images.bin", "points3D.bin", "points.ply"] {
        assert!(out.join("sparse/0").join(f).is_file(), "{f}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["segments"][0]["num_images"], 16);
    assert_eq!(summary["segments"][0]["first_image"], "frame_000001.png");
    assert_eq!(summary["segments"][0]["last_image"], "frame_000016.png");

    // Read back through the colmap crate and check the poses against ground truth.
    let rec = Reconstruction::read_binary(out.join("sparse/0")).unwrap();
    assert_eq!(rec.num_registered_images(), 16);
    let (rot, ate, path) = common::accuracy(&common::poses(&rec), &problem.poses).unwrap();
    assert!(
        rot < 0.5 && ate < 0.01 * path,
        "rot {rot} ate {ate} path {path}"
    );

    let Some(py) = python() else {
        assert!(
            !require_oracles(),
            "ENDOSFM_REQUIRE_ORACLES=1 but no Python oracle"
        );
        eprintln!("skipped: pycolmap comparison (no Python oracle)");
        return;
    };
    // pycolmap migrates databases in place: give it a copy.
    let db2 = dir.path().join("pycolmap.db");
    std::fs::copy(&db, &db2).unwrap();
    let o = Command::new(py)
        .arg("-c")
        .arg(PYCOLMAP_MAP)
        .arg(&db2)
        .arg(dir.path().join("pycolmap"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = String::from_utf8_lossy(&o.stdout);
    let v: serde_json::Value = serde_json::from_str(line.lines().last().unwrap()).unwrap();
    let theirs = v["registered"][0].as_u64().unwrap_or(0);
    eprintln!("pycolmap: {v}");
    assert!(16 >= theirs, "we register 16, pycolmap {theirs}");
}

#[test]
fn map_without_verified_pairs_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let mut problem = generate(&TubeSpec {
        num_frames: 4,
        num_points: 1000,
        ..Default::default()
    });
    problem.matches.clear();
    let db = dir.path().join("database.db");
    problem.write_database(&db).unwrap();
    let out = dir.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(["map", "--database"])
        .arg(&db)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("no verified image pairs"), "{stderr}");
    assert!(out.join("summary.json").is_file());

    // A missing database is a clear error too.
    let o = Command::new(env!("CARGO_BIN_EXE_endosfm"))
        .args(["map", "--database", "/nonexistent/db.db", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not exist"));
}
