//! Oracle: Ceres (pycolmap 4.2.1's bundle adjuster, through scripts/bench/ba_ceres.py) on the same
//! BAL file reaches the same cost from the same initial cost.
//!
//! Needs the Python venv (env ENDOSFM_PYTHON, else .endosfm/venv/bin/python); without it the test
//! prints "skipped: ..." unless ENDOSFM_REQUIRE_ORACLES=1.

use std::path::{Path, PathBuf};
use std::process::Command;

use endosfm_geometry::CameraModelId;
use endosfm_sfm::bundle_adjustment::bal::{read_bal, to_bal_form, write_bal};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{global_bundle_adjustment, BaOptions, Gauge};

fn python() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".endosfm/venv/bin/python"));
    if p.exists() {
        Some(p)
    } else if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
        panic!("ENDOSFM_REQUIRE_ORACLES=1 but no Python at {}", p.display());
    } else {
        None
    }
}

#[test]
fn same_costs_as_ceres() {
    let Some(py) = python() else {
        eprintln!("skipped: no Python venv for the Ceres oracle");
        return;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/bench/ba_ceres.py");
    let spec = SyntheticSpec {
        num_images: 12,
        num_points: 300,
        model: CameraModelId::Radial,
        shared_camera: false,
        seed: 77,
        ..Default::default()
    };
    let mut p = generate(&spec).initial;
    to_bal_form(&mut p).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.bal");
    write_bal(&path, &p).unwrap();
    let mut p = read_bal(&path).unwrap();
    let opts = BaOptions {
        gauge: Gauge::Unfixed,
        ..Default::default()
    };
    let s = global_bundle_adjustment(&mut p, &opts).unwrap();
    let out = Command::new(&py)
        .arg(&script)
        .arg(&path)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("No module named")
            && std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() != Ok("1")
        {
            eprintln!("skipped: {err}");
            return;
        }
        panic!("ceres script failed: {err}");
    }
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ci = j["initial_cost"].as_f64().unwrap();
    let cf = j["final_cost"].as_f64().unwrap();
    eprintln!(
        "endosfm {} -> {} ({} it), ceres {ci} -> {cf} ({} it)",
        s.initial_cost, s.final_cost, s.iterations, j["iterations"]
    );
    // Identical problem: the initial costs agree to rounding, which checks the BAL conventions.
    assert!(
        (ci - s.initial_cost).abs() < 1e-9 * ci,
        "initial {} vs ceres {ci}",
        s.initial_cost
    );
    // Same optimum (tolerance 1e-6 relative decrease on both sides).
    assert!(
        (cf - s.final_cost).abs() < 1e-4 * cf,
        "final {} vs ceres {cf}",
        s.final_cost
    );
    assert!(s.final_cost < 0.1 * s.initial_cost);
}
