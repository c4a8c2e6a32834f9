//! Reruns that never serve stale results, options checked before any work, and runs that cannot
//! collide (docs/RELIABILITY.md lists what each test here guarantees). Every test works on tiny
//! rendered scenes, and compares against a fresh run on the same input: the truth a rerun owes.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::os::unix::ffi::OsStringExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

mod common;
use common::{endosfm, pipeline_tools as tools_available, root, run_ok, stderr};

/// A rendered easy_pinhole clip (32 frames, 240 px; reconstructed with --step 2) and its camera
/// as reconstruct flags.
struct Clip {
    dir: PathBuf,
    camera: Vec<String>,
}

impl Clip {
    fn render(dir: &Path, scene_seed: u64) -> Clip {
        run_ok(
            endosfm()
                .args(["-q", "scene", "render"])
                .arg(root().join("scenes/easy_pinhole.toml"))
                .arg("--out")
                .arg(dir)
                .args(["--frames", "32", "--scale", "0.5", "--no-mesh"])
                .args(["--scene-seed", &scene_seed.to_string()]),
        );
        let (model, params) = common::scene_camera(dir);
        Clip {
            dir: dir.to_path_buf(),
            camera: vec!["--camera".into(), model, "--camera-params".into(), params],
        }
    }
    fn video(&self) -> PathBuf {
        self.dir.join("video.mp4")
    }
    fn frames(&self) -> PathBuf {
        self.dir.join("images")
    }
}

/// A temporary folder holding clip "a" (scene seed 1); `None` when the tools are missing.
fn rendered_clip() -> Option<(tempfile::TempDir, Clip)> {
    if !tools_available() {
        return None;
    }
    let tmp = tempfile::tempdir().unwrap();
    let clip = Clip::render(&tmp.path().join("a"), 1);
    Some((tmp, clip))
}

/// `endosfm --seed 3 reconstruct INPUT --out OUT CAMERA --overlap 4 --step 2 EXTRA...`.
fn reconstruct_command(clip: &Clip, input: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut cmd = endosfm();
    cmd.args(["--seed", "3", "reconstruct"])
        .arg(input)
        .arg("--out")
        .arg(out)
        .args(&clip.camera)
        .args(["--overlap", "4", "--step", "2"])
        .args(extra);
    cmd
}

/// [`reconstruct_command`], run to its end, unchecked.
fn reconstruct(clip: &Clip, input: &Path, out: &Path, extra: &[&str]) -> Output {
    reconstruct_command(clip, input, out, extra)
        .output()
        .expect("endosfm runs")
}

fn reconstruct_ok(clip: &Clip, input: &Path, out: &Path, extra: &[&str]) -> String {
    let o = reconstruct(clip, input, out, extra);
    assert!(o.status.success(), "reconstruct failed:\n{}", stderr(&o));
    stderr(&o)
}

/// The bytes of every file of a model folder, by name.
fn model(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        files.insert(
            entry.file_name().to_string_lossy().into_owned(),
            std::fs::read(entry.path()).unwrap(),
        );
    }
    assert!(
        files.contains_key("points3D.bin"),
        "{}: no model",
        dir.display()
    );
    files
}

/// Keypoints of every image of a database, by image name.
fn keypoints(db: &Path) -> BTreeMap<String, Vec<f32>> {
    let db = endosfm_colmap::Database::open_read_only(db).unwrap();
    db.images()
        .unwrap()
        .into_iter()
        .map(|im| {
            let kp = db.keypoints(im.image_id).unwrap().unwrap();
            (im.name, kp.data().to_vec())
        })
        .collect()
}

#[test]
fn a_different_video_into_an_existing_out_gives_that_videos_model() {
    if !tools_available() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let a = Clip::render(&tmp.path().join("a"), 1);
    let b = Clip::render(&tmp.path().join("b"), 2);
    let shared = tmp.path().join("shared");
    let fresh = tmp.path().join("fresh");
    reconstruct_ok(&a, &a.video(), &shared, &[]);
    let log = reconstruct_ok(&b, &b.video(), &shared, &[]);
    assert!(
        log.contains("extract: the input video or frame folder changed: starting over"),
        "{log}"
    );
    reconstruct_ok(&b, &b.video(), &fresh, &[]);
    assert_eq!(
        keypoints(&shared.join("database.db")),
        keypoints(&fresh.join("database.db")),
        "the rerun's keypoints are not those of a fresh run on the new video"
    );
    assert!(
        model(&shared.join("sparse/0")) == model(&fresh.join("sparse/0")),
        "the rerun's model differs from a fresh run's on the new video"
    );

    // The same input again: every stage is reused and says so.
    let log = reconstruct_ok(&b, &b.video(), &shared, &[]);
    for stage in ["extract", "match", "refine", "map"] {
        assert!(
            log.contains(&format!(
                "{stage}: finished earlier with the same inputs, skipped"
            )),
            "{log}"
        );
    }
    // A changed mapper option reruns the mapper alone, and says which option changed.
    let log = reconstruct_ok(&b, &b.video(), &shared, &["--set", "map.min-model-size=5"]);
    assert!(
        log.contains("map: options changed: --min-model-size 5 (was unset)"),
        "{log}"
    );
    assert!(log.contains("refine: finished earlier"), "{log}");

    // Another program writing the database makes its results untrustworthy: a clear error, and
    // --force recomputes everything.
    run_ok(
        endosfm()
            .args(["-q", "match", "--database"])
            .arg(shared.join("database.db"))
            .args(["--overlap", "2"]),
    );
    let o = reconstruct(&b, &b.video(), &shared, &["--set", "map.min-model-size=5"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("changed after endosfm's stage 'refine' wrote it"),
        "{}",
        stderr(&o)
    );
    let log = reconstruct_ok(&b, &b.video(), &shared, &["--force"]);
    assert!(log.contains("--force: starting over"), "{log}");
    assert!(model(&shared.join("sparse/0")) == model(&fresh.join("sparse/0")));
}

#[test]
fn reruns_refine_from_the_detections_and_honour_changed_extract_options() {
    let Some((tmp, clip)) = rendered_clip() else {
        return;
    };
    let out = tmp.path().join("run");
    reconstruct_ok(&clip, &clip.video(), &out, &[]);
    let first = model(&out.join("sparse/0"));
    let db = out.join("database.db");
    let refined = keypoints(&db);

    // --force starts from the detections, so it gives the first run's model, not a model of
    // keypoints refined twice.
    reconstruct_ok(&clip, &clip.video(), &out, &["--force"]);
    assert!(
        model(&out.join("sparse/0")) == first,
        "--force changed the model"
    );
    assert_eq!(keypoints(&db), refined);

    // Standalone refinement twice gives the same keypoints as once.
    let refine = || {
        run_ok(
            endosfm()
                .args(["-q", "refine"])
                .arg(clip.video())
                .arg("--database")
                .arg(&db),
        );
        keypoints(&db)
    };
    let once = refine();
    assert_eq!(
        refine(),
        once,
        "a second refinement moved refined keypoints again"
    );
    // Refinement off restores the detections exactly.
    run_ok(
        endosfm()
            .args(["-q", "refine"])
            .arg(clip.video())
            .arg("--database")
            .arg(&db)
            .arg("--off"),
    );
    let detections = keypoints(&db);
    assert_ne!(detections, once);
    assert_eq!(
        endosfm_colmap::Database::open_read_only(&db)
            .unwrap()
            .refined_images()
            .unwrap(),
        0
    );

    // A changed extraction option is honoured (it was ignored: every frame already had keypoints).
    let log = reconstruct_ok(
        &clip,
        &clip.video(),
        &out,
        &["--set", "extract.max-keypoints=1000"],
    );
    assert!(
        log.contains("extract: options changed: --max-keypoints 1000 (was unset)"),
        "{log}"
    );
    let db = endosfm_colmap::Database::open_read_only(&db).unwrap();
    let images = db.images().unwrap();
    assert!(!images.is_empty());
    for im in images {
        let n = db.keypoints(im.image_id).unwrap().unwrap().len();
        assert!(
            n <= 1000,
            "{}: {n} keypoints with --max-keypoints 1000",
            im.name
        );
    }
}

#[test]
fn models_are_replaced_whole_and_outputs_are_locked() {
    let Some((tmp, clip)) = rendered_clip() else {
        return;
    };
    let out = tmp.path().join("run");
    reconstruct_ok(&clip, &clip.video(), &out, &[]);
    let db = out.join("database.db");

    // A held lock on OUT: a second run stops at once and names the holder.
    let lock_file = out.join(".endosfm-lock");
    let held = std::fs::OpenOptions::new()
        .write(true)
        .open(&lock_file)
        .expect("the first run left its lock file");
    held.try_lock().expect("nobody holds it now");
    std::fs::write(&lock_file, format!("{}\n", std::process::id())).unwrap();
    let map = |extra: &[&str]| {
        endosfm()
            .args(["map", "--database"])
            .arg(&db)
            .arg("--out")
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = map(&[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        out.join("sparse/0/points3D.bin").is_file(),
        "{}",
        stderr(&o)
    );
    let expected = format!(
        "{} is in use by process {}",
        out.display(),
        std::process::id()
    );
    assert!(stderr(&o).contains(&expected), "{}", stderr(&o));
    let o = reconstruct(&clip, &clip.video(), &out, &[]);
    assert!(stderr(&o).contains(&expected), "{}", stderr(&o));
    assert!(
        out.join("sparse/0/points3D.bin").is_file(),
        "{}",
        stderr(&o)
    );
    drop(held);

    // A mapping that finds no model leaves no model of an earlier run behind.
    assert!(out.join("sparse/0/points3D.bin").is_file());
    let o = map(&["--min-model-size", "1000"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("no model"), "{}", stderr(&o));
    let left: Vec<_> = std::fs::read_dir(out.join("sparse")).unwrap().collect();
    assert!(left.is_empty(), "stale models survived: {left:?}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["num_registered_images"], 0, "{summary:#}");
    // No staging folder is left either.
    for entry in std::fs::read_dir(&out).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.starts_with("sparse."), "left behind: {name}");
    }
    // reconstruct notices that its model is gone and maps again.
    let log = reconstruct_ok(&clip, &clip.video(), &out, &[]);
    assert!(
        log.contains("map: its outputs are missing or were replaced"),
        "{log}"
    );
    assert!(out.join("sparse/0/points3D.bin").is_file());

    // A database nobody recorded (no stages.json) is never overwritten.
    std::fs::remove_file(out.join("stages.json")).unwrap();
    let before = std::fs::read(&db).unwrap();
    let o = reconstruct(&clip, &clip.video(), &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("what made it is unknown"),
        "{}",
        stderr(&o)
    );
    assert!(
        std::fs::read(&db).unwrap() == before,
        "the database was touched"
    );
}

#[test]
fn more_threads_than_sane_are_capped_with_a_warning() {
    let start = Instant::now();
    let mut child = endosfm()
        .args(["--threads", "100000", "scene", "list"])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("--threads 100000 still running after 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = child.wait_with_output().unwrap();
    assert!(status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--threads 100000: more than"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn non_utf8_paths_are_kept_byte_for_byte() {
    let Some((tmp, clip)) = rendered_clip() else {
        return;
    };
    let odd = |prefix: &str| {
        let mut name = prefix.as_bytes().to_vec();
        name.push(0xff);
        tmp.path().join(OsString::from_vec(name))
    };
    let input = odd("in_");
    std::fs::create_dir(&input).unwrap();
    for entry in std::fs::read_dir(clip.frames()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), input.join(entry.file_name())).unwrap();
    }
    let out = odd("o_");
    reconstruct_ok(&clip, &input, &out, &[]);
    assert!(out.join("sparse/0/points3D.bin").is_file());
    let mut names: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["a", "in_\u{fffd}", "o_\u{fffd}"], "wrote elsewhere");
}

#[test]
fn bad_options_fail_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("v.mp4");
    std::fs::write(&video, b"never decoded").unwrap();
    let out = tmp.path().join("run");
    // Usage errors exit 2, a missing path 1: both before OUT exists.
    let cases: [(&[&str], i32); 3] = [
        (&["--overlap", "0"], 2),
        (&["--pairs", "bogus"], 2),
        (&["--set", "map.image-path=/nonexistent/images"], 1),
    ];
    for (extra, code) in cases {
        let o = endosfm()
            .arg("reconstruct")
            .arg(&video)
            .arg("--out")
            .arg(&out)
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(code), "{extra:?}: {}", stderr(&o));
        assert!(!out.exists(), "{extra:?}: OUT was created before the check");
    }
    // map: an unreadable image path or an OUT that is a file fail before loading anything.
    let db = tmp.path().join("database.db");
    std::fs::write(&db, b"").unwrap();
    let file_out = tmp.path().join("file");
    std::fs::write(&file_out, b"x").unwrap();
    for (flag, value) in [("--image-path", Path::new("/nope")), ("--out", &file_out)] {
        let mut cmd = endosfm();
        cmd.args(["map", "--database"]).arg(&db);
        if flag != "--out" {
            cmd.arg("--out").arg(tmp.path().join("m"));
        }
        let o = cmd.arg(flag).arg(value).output().unwrap();
        assert_eq!(o.status.code(), Some(1), "{flag}: {}", stderr(&o));
        assert!(
            !tmp.path().join("m").exists(),
            "{flag}: OUT created before the check"
        );
        assert!(stderr(&o).contains(flag), "{}", stderr(&o));
    }
}

#[test]
fn refine_names_frames_it_cannot_find_and_map_stops_early_below_the_minimum_size() {
    let Some((tmp, clip)) = rendered_clip() else {
        return;
    };
    let out = tmp.path().join("run");
    reconstruct_ok(&clip, &clip.frames(), &out, &[]);
    let db = out.join("database.db");

    // A copy of the frame folder without three of the database's images.
    let partial = tmp.path().join("partial");
    std::fs::create_dir(&partial).unwrap();
    let mut names: Vec<String> = endosfm_colmap::Database::open_read_only(&db)
        .unwrap()
        .images()
        .unwrap()
        .into_iter()
        .map(|im| im.name)
        .collect();
    names.sort();
    for entry in std::fs::read_dir(clip.frames()).unwrap() {
        let name = entry.unwrap().file_name();
        if !names[..3].iter().any(|n| *n == *name.to_string_lossy()) {
            std::fs::copy(clip.frames().join(&name), partial.join(&name)).unwrap();
        }
    }
    let o = run_ok(
        endosfm()
            .arg("refine")
            .arg(&partial)
            .arg("--database")
            .arg(&db),
    );
    let log = stderr(&o);
    assert!(
        log.contains("3 of the database's paired images are not in") && log.contains(&names[0]),
        "{log}"
    );

    let o = endosfm()
        .args(["map", "--database"])
        .arg(&db)
        .arg("--out")
        .arg(tmp.path().join("m"))
        .args(["--min-model-size", "20"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("has 16 of the 16 images, fewer than the minimum model size 20"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_run_killed_in_any_stage_resumes_to_the_model_of_an_uninterrupted_run() {
    let Some((tmp, clip)) = rendered_clip() else {
        return;
    };
    let fresh = tmp.path().join("fresh");
    reconstruct_ok(&clip, &clip.video(), &fresh, &[]);
    let truth = model(&fresh.join("sparse/0"));
    for stage in ["extract", "match", "refine", "map"] {
        let out = tmp.path().join(format!("killed_in_{stage}"));
        let mut child = reconstruct_command(&clip, &clip.video(), &out, &[])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // SIGKILL as soon as stages.json says the stage is running (written before it starts).
        let started = |text: &str| {
            serde_json::from_str::<serde_json::Value>(text)
                .ok()
                .is_some_and(|v| v["stages"][stage]["state"] == "started")
        };
        let mut killed = false;
        while child.try_wait().unwrap().is_none() {
            if std::fs::read_to_string(out.join("stages.json")).is_ok_and(|t| started(&t)) {
                child.kill().unwrap();
                killed = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        child.wait().unwrap();
        eprintln!("{stage}: killed while running: {killed}");
        let log = reconstruct_ok(&clip, &clip.video(), &out, &[]);
        if killed {
            assert!(
                log.contains(&format!("{stage}: interrupted or failed in the last run"))
                    || (stage == "extract" && !log.contains("extract: finished earlier")),
                "{log}"
            );
        }
        assert!(
            model(&out.join("sparse/0")) == truth,
            "killed in {stage}: the resumed model differs from an uninterrupted run's"
        );
    }
}
