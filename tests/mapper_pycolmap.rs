//! `endosfm map` on databases written by pycolmap (synthesize_dataset: SIFT-style features, an
//! uncalibrated SIMPLE_RADIAL camera, exact ground truth), compared with pycolmap's own
//! incremental mapper on a copy of the same database.

use std::path::{Path, PathBuf};
use std::process::Command;

use endosfm_colmap::Reconstruction;

mod common;

fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("ENDOSFM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(".endosfm/venv/bin/python");
    p.exists().then_some(p)
}

/// Writes database.db and gt/ into argv[1], maps a copy with pycolmap, prints a JSON line.
const SYNTH: &str = r#"
import json, os, shutil, sys, time, pycolmap
out = sys.argv[1]
n = int(sys.argv[2])
o = pycolmap.SyntheticDatasetOptions()
o.num_rigs = 1
o.num_cameras_per_rig = 1
o.num_frames_per_rig = n
o.num_points3D = 400
o.inlier_match_ratio = 0.9
o.camera_has_prior_focal_length = False
pycolmap.set_random_seed(int(sys.argv[3]))
db_path = os.path.join(out, "database.db")
db = pycolmap.Database.open(db_path)
gt = pycolmap.synthesize_dataset(o, db)
db.close()
os.makedirs(os.path.join(out, "gt"), exist_ok=True)
gt.write(os.path.join(out, "gt"))
shutil.copy(db_path, os.path.join(out, "pycolmap.db"))
mo = pycolmap.IncrementalPipelineOptions()
mo.extract_colors = False
t = time.time()
recs = pycolmap.incremental_mapping(os.path.join(out, "pycolmap.db"), out, os.path.join(out, "pycolmap"), mo)
dt = time.time() - t
print(json.dumps({"time_s": dt, "registered": sorted([r.num_reg_images() for r in recs.values()], reverse=True)}))
"#;

#[test]
fn registers_at_least_as_many_as_pycolmap_on_synthesized_databases() {
    let Some(py) = python() else {
        let required = std::env::var("ENDOSFM_REQUIRE_ORACLES").is_ok_and(|v| v == "1");
        assert!(!required, "ENDOSFM_REQUIRE_ORACLES=1 but no Python oracle");
        eprintln!("skipped: no Python oracle (pycolmap)");
        return;
    };
    for (frames, seed) in [(15, 1), (25, 2)] {
        let dir = tempfile::tempdir().unwrap();
        let o = Command::new(&py)
            .arg("-c")
            .arg(SYNTH)
            .arg(dir.path())
            .arg(frames.to_string())
            .arg(seed.to_string())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
        let theirs = v["registered"][0].as_u64().unwrap_or(0) as usize;

        let out = dir.path().join("out");
        let o = Command::new(env!("CARGO_BIN_EXE_endosfm"))
            .args(["map", "--min-model-size", "3", "--database"])
            .arg(dir.path().join("database.db"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        eprintln!("{}", String::from_utf8_lossy(&o.stdout));
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let ours = Reconstruction::read_binary(out.join("sparse/0")).unwrap();
        eprintln!(
            "frames {frames}: ours {}, pycolmap {theirs} ({v})",
            ours.num_registered_images()
        );
        assert!(ours.num_registered_images() >= theirs);

        let gt = Reconstruction::read_binary(dir.path().join("gt")).unwrap();
        let truth = gt
            .images()
            .iter()
            .filter_map(|(&id, im)| im.cam_from_world.map(|p| (id, p)))
            .collect();
        let (rot, ate, path) = common::accuracy(&common::poses(&ours), &truth).unwrap();
        eprintln!("rotation error {rot:.4} deg, ATE {ate:.5}, path {path:.3}");
        assert!(rot < 0.5, "rotation error {rot}");
        assert!(ate < 0.01 * path, "ATE {ate} on path {path}");
    }
}
