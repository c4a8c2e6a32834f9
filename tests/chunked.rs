//! Chunked `reconstruct` (`--chunk-frames`) against the whole run of the same rendered video:
//! every frame in one merged model, the trajectory as accurate (ATE against the exact ground
//! truth no worse than 1.2 times the whole run's), the merged database and model readable by
//! pycolmap, and a rerun that finds everything done.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{endosfm, ort_available, require, root};

fn run_ok(cmd: &mut Command) -> String {
    String::from_utf8_lossy(&common::run_ok(cmd).stdout).into_owned()
}

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or(root().join(".endosfm/venv/bin/python"));
    p.is_file().then_some(p)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn chunked_reconstruction_matches_the_whole_run() {
    if !require("ONNX Runtime", ort_available())
        || !require(
            "ffmpeg",
            Command::new("ffmpeg").arg("-version").output().is_ok(),
        )
    {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", "96", "--scale", "0.5"],
    );
    let (model, params) = common::scene_camera(&scene);
    let model = model.as_str();
    let reconstruct = |out: &Path, extra: &[&str]| {
        let mut cmd = endosfm();
        cmd.args(["-q", "--seed", "3", "reconstruct"])
            .arg(scene.join("video.mp4"))
            .arg("--out")
            .arg(out)
            .args(["--camera", model, "--camera-params", &params])
            .args(["--overlap", "6", "--step", "2"])
            .args(extra);
        run_ok(&mut cmd)
    };
    let gt = |run: &Path| {
        let out = run.join("gt.json");
        run_ok(
            endosfm()
                .args(["eval", "gt"])
                .arg(run)
                .arg("--scene-gt")
                .arg(&scene)
                .arg("--json")
                .arg(&out),
        );
        json(&out)
    };

    let whole = tmp.path().join("whole");
    reconstruct(&whole, &["--chunk-frames", "0"]);
    assert!(!whole.join("chunks").exists());
    // Three chunks: frames 0..40, 28..68, 56..96, 12 decoded (6 kept) frames shared.
    let chunked = tmp.path().join("chunked");
    reconstruct(&chunked, &["--chunk-frames", "40", "--chunk-overlap", "12"]);
    for i in 0..3 {
        let d = chunked.join(format!("chunks/{i:03}"));
        assert!(
            d.join("stages.json").is_file() && d.join("sparse/0").is_dir(),
            "{}",
            d.display()
        );
    }
    let first = json(&chunked.join("chunks/001/summary.json"));
    assert_eq!(
        first["segments"][0]["first_image"], "frame_000028.png",
        "{first:#}"
    );

    let (w, c) = (gt(&whole), gt(&chunked));
    assert_eq!(w["registered_frames"], 48, "{w:#}");
    assert_eq!(c["registered_frames"], 48, "{c:#}");
    assert_eq!(
        c["largest_segment_frames"], 48,
        "every frame in one merged model: {c:#}"
    );
    let ate = |r: &serde_json::Value| {
        r["segments"][0]["trajectory"]["ate_fraction_of_path"]
            .as_f64()
            .unwrap()
    };
    let (ate_w, ate_c) = (ate(&w), ate(&c));
    eprintln!(
        "ATE whole {:.4} %, chunked {:.4} % of the path",
        100.0 * ate_w,
        100.0 * ate_c
    );
    assert!(
        ate_c <= 1.2 * ate_w.max(1e-4),
        "chunked ATE {ate_c} vs whole {ate_w}"
    );

    // The layout of an unchunked run, with the merge recorded.
    let summary = json(&chunked.join("summary.json"));
    assert_eq!(summary["num_images"], 48, "{summary:#}");
    assert_eq!(summary["segments"].as_array().unwrap().len(), 1);
    assert_eq!(
        summary["segments"][0]["span"],
        "frame_000000.png..frame_000094.png"
    );
    assert_eq!(summary["alignments"].as_array().unwrap().len(), 2);
    for stage in ["extract_s", "match_s", "refine_s", "map_s", "merge_s"] {
        assert!(
            summary["stages"][stage].as_f64().is_some(),
            "{stage}: {summary:#}"
        );
    }

    // A rerun resumes every chunk and skips the merge.
    let modified = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let before = modified(&chunked.join("sparse/0/points3D.bin"));
    reconstruct(&chunked, &["--chunk-frames", "40", "--chunk-overlap", "12"]);
    assert_eq!(before, modified(&chunked.join("sparse/0/points3D.bin")));

    if require("pycolmap", python().is_some()) {
        let script = format!(
            "import pycolmap\n\
             db = pycolmap.Database.open({db:?})\n\
             n = db.num_images(); k = db.num_keypoints(); g = db.num_verified_image_pairs()\n\
             db.close()\n\
             r = pycolmap.Reconstruction({m:?})\n\
             print(n, k > 0, g > 0, r.num_reg_images(), r.num_points3D())\n",
            db = chunked.join("database.db").display().to_string(),
            m = chunked.join("sparse/0").display().to_string()
        );
        let out = run_ok(Command::new(python().unwrap()).arg("-c").arg(script));
        let v: Vec<&str> = out.split_whitespace().collect();
        assert_eq!(v[..4], ["48", "True", "True", "48"], "pycolmap reads {out}");
        assert!(v[4].parse::<usize>().unwrap() > 500, "pycolmap reads {out}");
    }
}

#[test]
fn chunk_options_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let out = endosfm()
        .arg("reconstruct")
        .arg(&frames)
        .arg("--out")
        .arg(tmp.path().join("o"))
        .args(["--chunk-frames", "10", "--chunk-overlap", "10"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", common::stderr(&out));
    assert!(common::stderr(&out).contains("--chunk-overlap"));
}
