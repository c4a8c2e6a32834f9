//! `endosfm reconstruct` end to end on a rendered synthetic colonoscopy video with exact ground
//! truth: every frame registered in one segment, poses accurate after Sim3 alignment, the output
//! readable by pycolmap (the reference client), and a rerun resuming instead of recomputing.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{endosfm, ort_available, require, root};

/// Runs `cmd`, fails the test unless it succeeds, and returns its stdout.
fn run_ok(cmd: &mut Command) -> String {
    String::from_utf8_lossy(&common::run_ok(cmd).stdout).into_owned()
}

fn python() -> Option<PathBuf> {
    let p = std::env::var_os("ENDOSFM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or(root().join(".endosfm/venv/bin/python"));
    p.is_file().then_some(p)
}

#[test]
fn reconstructs_a_rendered_colonoscopy_video_accurately() {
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
    let run = tmp.path().join("run");
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", "48", "--scale", "0.5"],
    );
    let (model, params) = common::scene_camera(&scene);
    let model = model.as_str();

    let reconstruct = |extra: &[&str]| {
        let mut cmd = endosfm();
        cmd.args(["-q", "--seed", "7", "reconstruct"])
            .arg(scene.join("video.mp4"))
            .arg("--out")
            .arg(&run)
            .args([
                "--camera",
                model,
                "--camera-params",
                &params,
                "--overlap",
                "6",
                "--step",
                "2",
            ])
            .args(extra);
        run_ok(&mut cmd)
    };
    // The fast preset: keyframes mapped, every other frame localised into the same model.
    {
        let fast = tmp.path().join("fast");
        let mut cmd = endosfm();
        cmd.args(["-q", "--seed", "7", "reconstruct"])
            .arg(scene.join("video.mp4"))
            .arg("--out")
            .arg(&fast)
            .args(["--camera", model, "--camera-params", &params])
            .args(["--step", "2", "--preset", "fast"]);
        run_ok(&mut cmd);
        let stages: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fast.join("stages.json")).unwrap())
                .unwrap();
        assert_eq!(
            stages["stages"]["match"]["options"]["sampler"][0], "progressive",
            "the fast preset samples verification progressively"
        );
        let keyframes = std::fs::read_to_string(fast.join("keyframes.txt")).unwrap();
        let num_keyframes = keyframes.lines().count();
        assert!((3..24).contains(&num_keyframes), "{keyframes}");
        let csv = std::fs::read_to_string(fast.join("frames.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let status = header
            .iter()
            .position(|h| *h == "status")
            .expect("status column");
        let statuses: Vec<String> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(status).unwrap_or("").to_string())
            .collect();
        assert_eq!(statuses.len(), 24, "{csv}");
        assert_eq!(
            statuses.iter().filter(|s| *s == "keyframe").count(),
            num_keyframes,
            "{csv}"
        );
        assert_eq!(
            statuses.iter().filter(|s| *s == "localised").count(),
            24 - num_keyframes,
            "{csv}"
        );
        let json = tmp.path().join("gt_fast.json");
        run_ok(
            endosfm()
                .args(["eval", "gt"])
                .arg(&fast)
                .arg("--scene-gt")
                .arg(&scene)
                .arg("--json")
                .arg(&json),
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(report["largest_segment_frames"], 24, "{report:#}");
        let seg = &report["segments"][0];
        let ate = seg["trajectory"]["ate_fraction_of_path"].as_f64().unwrap();
        let rot_median = seg["rotation_error_percentiles_deg"][4].as_f64().unwrap();
        assert!(
            ate < 0.01,
            "fast preset: ATE {:.3}% of the path",
            100.0 * ate
        );
        assert!(
            rot_median < 0.5,
            "fast preset: rotation p50 {rot_median:.3} deg"
        );
    }

    reconstruct(&[]);
    assert!(run.join("database.db").is_file() && run.join("sparse/0/cameras.bin").is_file());
    assert!(run.join("sparse/0/points.ply").is_file());
    // Frame selection logged its decision for every decoded frame.
    let csv = std::fs::read_to_string(run.join("frames.csv")).unwrap();
    assert!(csv.starts_with("index,timestamp_s,kept,reason"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 24, "{csv}");

    let json = tmp.path().join("gt.json");
    run_ok(
        endosfm()
            .args(["eval", "gt"])
            .arg(&run)
            .arg("--scene-gt")
            .arg(&scene)
            .arg("--json")
            .arg(&json),
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // Every second frame goes in (--step 2); every one of them must register, in one segment.
    assert_eq!(report["ground_truth_frames"], 48);
    assert_eq!(report["registered_frames"], 24, "{report:#}");
    assert_eq!(report["largest_segment_frames"], 24);
    let seg = &report["segments"][0];
    let ate = seg["trajectory"]["ate_fraction_of_path"].as_f64().unwrap();
    let rot_median = seg["rotation_error_percentiles_deg"][4].as_f64().unwrap();
    assert!(
        ate < 0.01,
        "ATE {:.3}% of the path (target < 1%)",
        100.0 * ate
    );
    assert!(
        rot_median < 0.5,
        "median rotation error {rot_median:.3} deg (target < 0.5)"
    );
    // The points against the true wall (rebuilt from the scene's scene.toml): the ground truth's
    // own points lie on it, the reconstruction's within a few per cent of their depth.
    let surface = &seg["surface"];
    let depth_fraction = surface["median_relative"].as_f64().unwrap();
    assert!(surface["points"].as_u64().unwrap() > 100, "{surface:#}");
    assert!(depth_fraction < 0.03, "surface error {surface:#}");
    let truth_json = tmp.path().join("gt_truth.json");
    run_ok(
        endosfm()
            .args(["eval", "gt"])
            .arg(scene.join("sparse/0"))
            .arg("--scene-gt")
            .arg(&scene)
            .arg("--json")
            .arg(&truth_json),
    );
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&truth_json).unwrap()).unwrap();
    let own = &truth["segments"][0]["surface"];
    assert!(
        own["p90"].as_f64().unwrap() < 1e-6,
        "the truth against its own wall: {own:#}"
    );

    // The default matcher (the int8 AVX-512 VNNI kernel with exact re-scoring, where the CPU has
    // it) finds exactly the f32 path's matches on real XFeat descriptors of neighbouring frames,
    // not only on the random unit vectors of the benchmark.
    {
        use endosfm_matching::{
            match_descriptors, match_descriptors_f32, DescriptorFormat, DescriptorSet, MatchOptions,
        };
        let db = endosfm_colmap::Database::open_read_only(run.join("database.db")).unwrap();
        let mut ids: Vec<u32> = db.images().unwrap().iter().map(|i| i.image_id).collect();
        ids.sort();
        let set = |id: u32| {
            let d = db.descriptors(id).unwrap().expect("descriptors written");
            DescriptorSet::from_db(&d, DescriptorFormat::Auto, id).unwrap()
        };
        let opts = MatchOptions::default();
        let mut total = 0;
        for w in ids.windows(2).take(4) {
            let (a, b) = (set(w[0]), set(w[1]));
            let fast = match_descriptors(&a, &b, &opts).unwrap();
            let reference = match_descriptors_f32(&a, &b, &opts).unwrap();
            assert_eq!(fast, reference, "images {} and {}", w[0], w[1]);
            total += fast.len();
        }
        assert!(total > 4 * 300, "only {total} matches over 4 pairs");
        let vnni = std::arch::is_x86_feature_detected!("avx512vnni");
        eprintln!("int8 MNN (AVX-512 VNNI: {vnni}) = f32 MNN on 4 real pairs, {total} matches");
    }

    // The summary records the time of every stage.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    for stage in ["extract_s", "match_s", "refine_s", "map_s"] {
        assert!(
            summary["stages"][stage].as_f64().is_some(),
            "summary.json lacks stages.{stage}: {summary:#}"
        );
    }

    // A rerun with the same options skips every stage: the model files stay untouched.
    let modified = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let before = modified(&run.join("sparse/0/points3D.bin"));
    reconstruct(&[]);
    assert_eq!(
        before,
        modified(&run.join("sparse/0/points3D.bin")),
        "the rerun recomputed the model"
    );

    if require("pycolmap", python().is_some()) {
        let script = format!(
            "import pycolmap\nr = pycolmap.Reconstruction({:?})\nprint(r.num_reg_images(), r.num_points3D())\n",
            run.join("sparse/0").display().to_string()
        );
        let out = run_ok(Command::new(python().unwrap()).arg("-c").arg(script));
        let counts: Vec<usize> = out.split_whitespace().map(|v| v.parse().unwrap()).collect();
        assert_eq!(counts[0], 24, "pycolmap reads {out}");
        assert!(counts[1] > 500, "pycolmap reads {out}");
    }
}

#[test]
fn bad_reconstruct_input_is_a_clear_error() {
    let out = endosfm()
        .args(["reconstruct", "/nonexistent/clip_404.mp4", "--out"])
        .arg(std::env::temp_dir().join("endosfm_never"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("clip_404.mp4"));
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("v.mp4");
    std::fs::write(&video, b"not a video").unwrap();
    let out = endosfm()
        .arg("reconstruct")
        .arg(&video)
        .arg("--out")
        .arg(tmp.path().join("o"))
        .args(["--set", "extract.no-such-flag=1"])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-flag"));
}
