//! `endosfm batch`: a manifest of rendered videos run by the local engine and by a real
//! single-node Slurm (scripts/slurm/start.sh), with byte-identical models; manifest errors
//! before any job runs; a failed job reported with its error line and rerun alone once fixed.
//! Without Slurm the Slurm parts skip, unless ENDOSFM_REQUIRE_ORACLES is set (CI): then they fail
//! and say why.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{endosfm, ort_available};

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("endosfm runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}",
        out.status,
        text(&out)
    );
    out
}

fn require(what: &str, why_not: Option<String>) -> bool {
    if let Some(why) = &why_not {
        assert!(
            std::env::var_os("ENDOSFM_REQUIRE_ORACLES").is_none(),
            "{what} is required (ENDOSFM_REQUIRE_ORACLES): {why}"
        );
        eprintln!("skipped: {what} not available: {why}");
    }
    why_not.is_none()
}

/// ONNX Runtime and ffmpeg, for any job to run.
fn pipeline_available() -> bool {
    require(
        "ONNX Runtime",
        (!ort_available()).then(|| "run scripts/setup.sh".to_string()),
    ) && require(
        "ffmpeg",
        Command::new("ffmpeg")
            .arg("-version")
            .output()
            .err()
            .map(|e| e.to_string()),
    )
}

/// Why this machine has no usable Slurm, if it has none: sinfo must answer with an idle (or busy)
/// node and sbatch must be there.
fn slurm_unavailable() -> Option<String> {
    let hint = "scripts/slurm/start.sh starts a single-node cluster (as root, after scripts/setup.sh --test)";
    let out = match Command::new("sinfo").args(["-h", "-o", "%T"]).output() {
        Ok(o) => o,
        Err(e) => return Some(format!("sinfo: {e}; {hint}")),
    };
    let states = String::from_utf8_lossy(&out.stdout).to_string();
    if !out.status.success() {
        return Some(format!(
            "sinfo failed ({}): {}; {hint}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    if !states
        .lines()
        .any(|s| ["idle", "mixed", "allocated"].contains(&s.trim()))
    {
        return Some(format!("no node is up (sinfo: {}); {hint}", states.trim()));
    }
    if let Err(e) = Command::new("sbatch").arg("--version").output() {
        return Some(format!("sbatch: {e}; {hint}"));
    }
    None
}

/// A rendered 32-frame scene: (video, camera model, parameters).
fn render(dir: &Path, seed: u32) -> (PathBuf, String, String) {
    render_frames(dir, seed, 32)
}

fn video_table(path: &Path, name: &str, model: &str, params: &str) -> String {
    format!(
        "[[video]]\npath = \"{}\"\nname = \"{name}\"\ncamera = \"{model}\"\ncamera-params = \"{params}\"\n\
         set = [\"match.overlap=4\", \"extract.step=2\"]\n\n",
        path.display()
    )
}

fn batch_run(manifest: &Path, out: &Path, engine: &str) -> Output {
    let mut cmd = endosfm();
    cmd.args(["--seed", "3", "batch", "run"])
        .arg(manifest)
        .arg("--out")
        .arg(out)
        .args(["--engine", engine, "--wait"]);
    if engine == "slurm" {
        cmd.args(["--cpus", "1", "--mem", "500M", "--time", "00:20:00"]);
    }
    cmd.output().expect("endosfm runs")
}

/// `batch status DIR`: (name, state, rest of the line) per job; it must exit 0.
fn status(dir: &Path) -> Vec<(String, String, String)> {
    let out = run_ok(endosfm().args(["batch", "status"]).arg(dir));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            let mut it = l.split_whitespace();
            let name = it.next().unwrap().to_string();
            let state = it.next().unwrap().to_string();
            (name, state, it.collect::<Vec<_>>().join(" "))
        })
        .collect()
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn local_and_slurm_engines_give_byte_identical_models() {
    if !pipeline_available() {
        return;
    }
    let slurm = slurm_unavailable();
    let tmp = tempfile::tempdir().unwrap();
    let mut manifest = String::new();
    for (name, seed) in [("first", 1), ("second", 2)] {
        let (video, model, params) = render(&tmp.path().join(format!("scene_{name}")), seed);
        manifest += &video_table(&video, name, &model, &params);
    }
    let manifest_path = tmp.path().join("archive.toml");
    std::fs::write(&manifest_path, manifest).unwrap();

    let local = tmp.path().join("local");
    let out = batch_run(&manifest_path, &local, "local");
    assert!(out.status.success(), "{}", text(&out));
    for (name, state, _) in status(&local) {
        assert_eq!(state, "done", "{name}");
    }
    // A rerun of a finished batch runs nothing.
    let again = batch_run(&manifest_path, &local, "local");
    assert!(again.status.success(), "{}", text(&again));
    assert!(
        text(&again).contains("2 done already, 0 to run"),
        "{}",
        text(&again)
    );

    if !require("Slurm", slurm) {
        return;
    }
    let cluster = tmp.path().join("slurm");
    let out = batch_run(&manifest_path, &cluster, "slurm");
    assert!(out.status.success(), "{}", text(&out));
    let script = std::fs::read_to_string(cluster.join("slurm/batch.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-1\n"), "{script}");
    let lines = status(&cluster);
    assert_eq!(lines.len(), 2, "{lines:?}");
    for (name, state, rest) in &lines {
        assert_eq!(state, "done", "{name}: {rest}");
        assert!(rest.contains("slurm "), "{name}: {rest}");
        let job: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(cluster.join(name).join("job.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(job["engine"], "slurm");
        assert!(
            job["slurm_job_id"]
                .as_str()
                .is_some_and(|id| id.contains('_')),
            "{job}"
        );
        let model_local = local.join(name).join("sparse/0");
        let model_slurm = cluster.join(name).join("sparse/0");
        let names = files(&model_local);
        assert!(names.contains(&"points3D.bin".to_string()), "{names:?}");
        assert_eq!(names, files(&model_slurm), "{name}");
        for f in &names {
            assert!(
                std::fs::read(model_local.join(f)).unwrap()
                    == std::fs::read(model_slurm.join(f)).unwrap(),
                "{name}: sparse/0/{f} differs between the local and the Slurm engine"
            );
        }
    }
}

#[test]
fn a_manifest_with_a_missing_video_fails_before_any_job_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let present = tmp.path().join("present.mp4");
    std::fs::write(&present, b"not looked at").unwrap();
    let manifest = tmp.path().join("archive.toml");
    std::fs::write(
        &manifest,
        format!(
            "{}{}",
            video_table(&present, "present", "PINHOLE", "120,120,120,120"),
            "[[video]]\npath = \"missing.mp4\"\n"
        ),
    )
    .unwrap();
    let out = tmp.path().join("runs");
    for engine in ["local", "slurm"] {
        let res = batch_run(&manifest, &out, engine);
        assert_eq!(res.status.code(), Some(2), "{}", text(&res));
        let errors: Vec<String> = text(&res)
            .lines()
            .filter(|l| l.starts_with("error:"))
            .map(str::to_string)
            .collect();
        assert_eq!(errors.len(), 1, "{}", text(&res));
        let expected = format!(
            "{}:9: path: no such video file or frame folder",
            manifest.display()
        );
        assert!(errors[0].contains(&expected), "{errors:?}");
        assert!(errors[0].contains("missing.mp4"), "{errors:?}");
        assert!(
            !out.exists(),
            "nothing may be written before the manifest is valid"
        );
    }
    // An unknown key and a bad `set` string name their line too.
    std::fs::write(
        &manifest,
        format!(
            "{}{}",
            video_table(&present, "present", "PINHOLE", "120,120,120,120"),
            "[[video]]\npath = \"present.mp4\"\nname = \"again\"\nset = [\"extract.no-such-flag=1\"]\n"
        ),
    )
    .unwrap();
    let res = batch_run(&manifest, &out, "local");
    assert_eq!(res.status.code(), Some(2), "{}", text(&res));
    assert!(
        text(&res).contains("archive.toml:11: set:"),
        "{}",
        text(&res)
    );
    assert!(text(&res).contains("no-such-flag"), "{}", text(&res));
    assert!(!out.exists());
}

#[test]
fn a_failed_job_is_reported_and_a_rerun_runs_only_it() {
    if !pipeline_available() {
        return;
    }
    let slurm = slurm_unavailable();
    let tmp = tempfile::tempdir().unwrap();
    let (video, model, params) = render(&tmp.path().join("scene"), 5);
    let broken = tmp.path().join("broken.mp4");
    let manifest = tmp.path().join("archive.toml");
    std::fs::write(
        &manifest,
        format!(
            "{}{}",
            video_table(&video, "good", &model, &params),
            video_table(&broken, "broken", &model, &params)
        ),
    )
    .unwrap();
    let mut engines = vec!["local"];
    if require("Slurm", slurm) {
        engines.push("slurm");
    }
    for engine in engines {
        std::fs::write(&broken, b"this is not a video\n").unwrap();
        let dir = tmp.path().join(format!("runs_{engine}"));
        let res = batch_run(&manifest, &dir, engine);
        assert!(
            !res.status.success(),
            "{engine}: a failed job must fail the batch\n{}",
            text(&res)
        );
        assert_eq!(res.status.code(), Some(1), "{}", text(&res));
        let lines = status(&dir);
        assert_eq!(lines[0].0, "good");
        assert_eq!(lines[0].1, "done", "{engine}: {lines:?}");
        assert_eq!(lines[1].0, "broken");
        assert_eq!(lines[1].1, "failed", "{engine}: {lines:?}");
        assert!(
            lines[1]
                .2
                .contains("broken.mp4: not a video ffmpeg can read"),
            "{engine}: the error line: {lines:?}"
        );
        let job: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("broken/job.json")).unwrap())
                .unwrap();
        assert_eq!(job["state"], "failed");
        assert_eq!(job["exit_code"], 1);
        assert!(!job["error"].as_str().unwrap().contains('\n'));
        let good_json = std::fs::read(dir.join("good/job.json")).unwrap();
        let good_model = std::fs::read(dir.join("good/sparse/0/points3D.bin")).unwrap();

        // Fixed: the rerun runs the broken job only.
        std::fs::copy(&video, &broken).unwrap();
        let res = batch_run(&manifest, &dir, engine);
        assert!(res.status.success(), "{engine}: {}", text(&res));
        assert!(
            text(&res).contains("1 done already, 1 to run"),
            "{engine}: {}",
            text(&res)
        );
        if engine == "slurm" {
            let script = std::fs::read_to_string(dir.join("slurm/batch.sbatch")).unwrap();
            assert!(script.contains("#SBATCH --array=1\n"), "{script}");
            let subs: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("slurm/submissions.json")).unwrap(),
            )
            .unwrap();
            assert_eq!(subs.as_array().unwrap().len(), 2, "{subs}");
            assert_eq!(subs[1]["indices"], serde_json::json!([1]), "{subs}");
        }
        assert_eq!(
            std::fs::read(dir.join("good/job.json")).unwrap(),
            good_json,
            "good was run again"
        );
        assert_eq!(
            std::fs::read(dir.join("good/sparse/0/points3D.bin")).unwrap(),
            good_model
        );
        for (name, state, rest) in status(&dir) {
            assert_eq!(state, "done", "{engine}: {name}: {rest}");
        }
    }
}

#[test]
fn a_cancelled_slurm_task_shows_as_failed_not_running() {
    if !pipeline_available() || !require("Slurm", slurm_unavailable()) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (video, model, params) = render(&tmp.path().join("scene"), 7);
    let manifest = tmp.path().join("archive.toml");
    std::fs::write(&manifest, video_table(&video, "only", &model, &params)).unwrap();
    let dir = tmp.path().join("runs");
    // Submitted without --wait: batch run returns once the array is queued.
    run_ok(
        endosfm()
            .args(["batch", "run"])
            .arg(&manifest)
            .arg("--out")
            .arg(&dir)
            .args(["--engine", "slurm", "--cpus", "1", "--mem", "500M"]),
    );
    let job = || -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("only/job.json")).unwrap()).unwrap()
    };
    let id = job()["slurm_job_id"].as_str().unwrap().to_string();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while job()["state"] != "running" {
        assert!(
            std::time::Instant::now() < deadline,
            "the task never started: {}",
            job()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let array = id.split('_').next().unwrap();
    run_ok(Command::new("scancel").arg(array));
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let lines = status(&dir);
        if lines[0].1 == "failed" {
            assert!(
                lines[0]
                    .2
                    .contains(&format!("Slurm task {id} ended without reporting")),
                "{lines:?}"
            );
            break;
        }
        assert_eq!(lines[0].1, "running", "{lines:?}");
        assert!(
            std::time::Instant::now() < deadline,
            "still {lines:?} after scancel"
        );
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
}

/// A rendered scene of `frames` frames: (video, camera model, parameters).
fn render_frames(dir: &Path, seed: u32, frames: u32) -> (PathBuf, String, String) {
    let (frames, seed) = (frames.to_string(), seed.to_string());
    common::render_scene(
        "scenes/easy_pinhole.toml",
        dir,
        &[
            "--frames",
            &frames,
            "--scale",
            "0.5",
            "--no-mesh",
            "--scene-seed",
            &seed,
        ],
    );
    let (model, params) = common::scene_camera(dir);
    (dir.join("video.mp4"), model, params)
}

fn job_json(dir: &Path, name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(name).join("job.json")).unwrap())
        .unwrap()
}

#[test]
fn a_chunked_video_runs_as_chunk_tasks_then_a_dependent_merge_on_both_engines() {
    if !pipeline_available() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // 48 decoded frames in chunks of 24 sharing 12: chunks 0..24, 12..36, 24..48.
    let (video, model, params) = render_frames(&tmp.path().join("scene"), 5, 48);
    let manifest = tmp.path().join("archive.toml");
    std::fs::write(
        &manifest,
        video_table(&video, "long", &model, &params) + "chunk-frames = 24\nchunk-overlap = 12\n",
    )
    .unwrap();
    let chunks = ["long/chunks/000", "long/chunks/001", "long/chunks/002"];

    let local = tmp.path().join("local");
    let out = batch_run(&manifest, &local, "local");
    assert!(out.status.success(), "{}", text(&out));
    let lines = status(&local);
    let names: Vec<&str> = lines.iter().map(|l| l.0.as_str()).collect();
    assert_eq!(names, [&chunks[..], &["long"]].concat(), "{lines:?}");
    assert!(lines.iter().all(|l| l.1 == "done"), "{lines:?}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(local.join("long/summary.json")).unwrap())
            .unwrap();
    // extract.step=2: 24 kept frames, every one in the one merged model.
    assert_eq!(summary["num_registered_images"], 24, "{summary}");
    assert_eq!(
        summary["segments"].as_array().unwrap().len(),
        1,
        "{summary}"
    );
    assert!(local.join("long/report.html").is_file());
    let again = batch_run(&manifest, &local, "local");
    assert!(
        text(&again).contains("4 done already, 0 to run"),
        "{}",
        text(&again)
    );

    if !require("Slurm", slurm_unavailable()) {
        return;
    }
    // Without --wait, one task at a time (2 CPUs each): the last chunk is still queued when it is
    // cancelled, and the merge must not run on what that chunk's folder does not hold.
    let cluster = tmp.path().join("slurm");
    run_ok(
        endosfm()
            .args(["--seed", "3", "batch", "run"])
            .arg(&manifest)
            .arg("--out")
            .arg(&cluster)
            .args(["--engine", "slurm", "--cpus", "2", "--mem", "500M"]),
    );
    let last = job_json(&cluster, chunks[2])["slurm_job_id"]
        .as_str()
        .unwrap()
        .to_string();
    run_ok(Command::new("scancel").arg(&last));
    let merge_id = job_json(&cluster, "long")["slurm_job_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(
        !merge_id.contains('_'),
        "the merge is a job of its own: {merge_id}"
    );
    let script = std::fs::read_to_string(cluster.join("slurm/merge-long.sbatch")).unwrap();
    assert!(
        script.contains("--index 3\n") && !script.contains("--array"),
        "{script}"
    );
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    let lines = loop {
        let lines = status(&cluster);
        if ["done", "failed"].contains(&lines[3].1.as_str()) {
            break lines;
        }
        assert!(std::time::Instant::now() < deadline, "{lines:?}");
        std::thread::sleep(std::time::Duration::from_millis(500));
    };
    assert_eq!(lines[2].1, "failed", "{lines:?}");
    assert_eq!(lines[3].1, "failed", "{lines:?}");
    assert!(
        lines[3].2.contains("not merged: long/chunks/002"),
        "{lines:?}"
    );
    assert!(!cluster.join("long/sparse/0").exists(), "{lines:?}");
    // A rerun submits only the cancelled chunk and the merge.
    let out = batch_run(&manifest, &cluster, "slurm");
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("2 done already, 2 to run"),
        "{}",
        text(&out)
    );
    let script = std::fs::read_to_string(cluster.join("slurm/batch.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=2\n"), "{script}");
    assert!(status(&cluster).iter().all(|l| l.1 == "done"));
    let model_files = files(&local.join("long/sparse/0"));
    assert!(model_files.contains(&"points3D.bin".to_string()));
    let compared = model_files.iter().map(|f| format!("sparse/0/{f}"));
    for f in std::iter::once("database.db".to_string()).chain(compared) {
        assert!(
            std::fs::read(local.join("long").join(&f)).unwrap()
                == std::fs::read(cluster.join("long").join(&f)).unwrap(),
            "long/{f} differs between the local and the Slurm engine"
        );
    }
}
