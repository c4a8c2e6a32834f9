//! `extract --device`: on a machine without CUDA (the CPU build of ONNX Runtime that setup.sh
//! installs), `auto` falls back to the CPU with a warning and records the provider that ran,
//! `cuda` is an error that says why, `cpu` runs without a warning.

use std::process::Command;

mod common;
use common::{endosfm, pipeline_tools, stderr};

#[test]
fn device_auto_falls_back_and_cuda_without_it_is_an_error() {
    if !pipeline_tools() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", "4", "--scale", "0.25"],
    );
    let extract = |dir: &str, device: &str| -> std::process::Output {
        let mut cmd: Command = endosfm();
        cmd.args(["extract"])
            .arg(scene.join("video.mp4"))
            .arg("--database")
            .arg(tmp.path().join(dir).join("database.db"))
            .args(["--device", device, "--keep-all-frames"]);
        cmd.output().unwrap()
    };
    let record = |dir: &str| -> serde_json::Value {
        let text = std::fs::read_to_string(tmp.path().join(dir).join("extract.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let cuda_in_library = {
        let out = extract("cuda", "cuda");
        if out.status.success() {
            // A CUDA build on a GPU machine: then it must say so.
            assert_eq!(record("cuda")["provider"], "CUDAExecutionProvider");
            true
        } else {
            assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
            assert!(
                stderr(&out).contains("--device cuda:"),
                "the error names the option: {}",
                stderr(&out)
            );
            false
        }
    };
    let out = extract("auto", "auto");
    assert!(out.status.success(), "{}", stderr(&out));
    let provider = if cuda_in_library {
        "CUDAExecutionProvider"
    } else {
        assert!(
            stderr(&out).contains("running on the CPU"),
            "auto warns when it falls back: {}",
            stderr(&out)
        );
        "CPUExecutionProvider"
    };
    assert_eq!(record("auto")["provider"], provider);
    assert_eq!(record("auto")["device"], "auto");
    let out = extract("cpu", "cpu");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        !stderr(&out).contains("running on the CPU"),
        "{}",
        stderr(&out)
    );
    assert_eq!(record("cpu")["provider"], "CPUExecutionProvider");
    let out = extract("bad", "tpu");
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
}
