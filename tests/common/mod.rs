//! What the integration tests share: the binary under test, the checkout, and the rule that a
//! missing tool skips a test locally but fails it in CI (`ENDOSFM_REQUIRE_ORACLES`, set by
//! scripts/test.sh). Each test file includes it with `mod common;` and uses what it needs.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Output};

use endosfm_colmap::Reconstruction;
use endosfm_eval::{pose_pairs_by_id, trajectory_errors, AlignOptions};
use endosfm_geometry::stats;
use endosfm_geometry::Rigid3;

/// The `endosfm` binary of this build.
pub fn endosfm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
}

/// The checkout's root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Whether `what` is available; when it is not, a skip message locally and a failure in CI.
pub fn require(what: &str, ok: bool) -> bool {
    if !ok {
        assert!(
            std::env::var_os("ENDOSFM_REQUIRE_ORACLES").is_none(),
            "{what} is required (ENDOSFM_REQUIRE_ORACLES)"
        );
        eprintln!("skipped: {what} not available (run scripts/setup.sh --test)");
    }
    ok
}

/// ONNX Runtime: `ORT_DYLIB_PATH` or what scripts/setup.sh installed.
pub fn ort_available() -> bool {
    std::env::var_os("ORT_DYLIB_PATH").is_some()
        || root().join(".endosfm/lib/libonnxruntime.so").exists()
}

/// ffmpeg on the PATH or where scripts/setup.sh put it.
pub fn ffmpeg_available() -> bool {
    Command::new("ffmpeg").arg("-version").output().is_ok()
        || root().join(".endosfm/bin/ffmpeg").is_file()
}

/// ONNX Runtime and ffmpeg, each through [`require`].
pub fn pipeline_tools() -> bool {
    require("ONNX Runtime", ort_available()) && require("ffmpeg", ffmpeg_available())
}

/// A command's stderr as text.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Runs `cmd` and fails the test, with its stderr, unless it succeeds.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("the command runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}",
        out.status,
        stderr(&out)
    );
    out
}

/// The camera of a rendered scene folder (`endosfm scene render --out DIR`): its COLMAP model
/// name and its parameters as `--camera-params` takes them ("f,cx,cy" or "fx,fy,cx,cy,...").
pub fn scene_camera(scene: &std::path::Path) -> (String, String) {
    let path = scene.join("sparse/0_text/cameras.txt");
    let cameras =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let line = cameras
        .lines()
        .find(|l| !l.starts_with('#') && !l.trim().is_empty())
        .unwrap_or_else(|| panic!("{}: no camera", path.display()));
    let fields: Vec<&str> = line.split_whitespace().collect();
    (fields[1].to_string(), fields[4..].join(","))
}

/// Renders the scene file `spec` (relative to the checkout) into `out` with the extra
/// `scene render` arguments, failing the test if it does not render.
pub fn render_scene(spec: &str, out: &std::path::Path, extra: &[&str]) {
    run_ok(
        endosfm()
            .args(["-q", "scene", "render"])
            .arg(root().join(spec))
            .arg("--out")
            .arg(out)
            .args(extra),
    );
}

/// The registered images' poses of `rec` by image id.
pub fn poses(rec: &Reconstruction) -> BTreeMap<u32, Rigid3> {
    rec.images()
        .iter()
        .filter_map(|(&id, im)| im.cam_from_world.map(|p| (id, p)))
        .collect()
}

/// (median rotation error in degrees, ATE RMSE, ground-truth path length) of the `estimate` poses
/// (cam_from_world by image id) against `truth`, as the eval crate measures every run.
pub fn accuracy(
    estimate: &BTreeMap<u32, Rigid3>,
    truth: &BTreeMap<u32, Rigid3>,
) -> Option<(f64, f64, f64)> {
    let t = trajectory_errors(&pose_pairs_by_id(estimate, truth), &AlignOptions::default())?;
    let rot = stats::median(&t.rotation_errors_deg)?;
    Some((rot, t.ate_rmse, t.reference_path_length))
}
