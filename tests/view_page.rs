//! `endosfm view` in a real headless browser (Debian's chromium, installed by `scripts/setup.sh
//! --test`): a rendered scene is reconstructed, its page written and loaded; the page's script
//! must run without errors, draw the model (non-blank canvas pixels read back from the canvas)
//! and put one timeline entry per decoded frame of frames.csv.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{endosfm, ort_available, require, root};

/// Runs `cmd`, fails the test unless it succeeds, and returns its stdout.
fn run_ok(cmd: &mut Command) -> String {
    String::from_utf8_lossy(&common::run_ok(cmd).stdout).into_owned()
}

/// `ENDOSFM_CHROMIUM`, else `chromium` or `chromium-browser` on PATH.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ENDOSFM_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    ["chromium", "chromium-browser"]
        .into_iter()
        .find_map(|name| {
            Command::new(name)
                .arg("--version")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .ok()
                .filter(|s| s.success())
                .map(|_| PathBuf::from(name))
        })
}

/// Runs headless chromium on `url` with `extra` arguments; (stdout, stderr, seconds). Killed
/// after 90 s (a hung browser fails the test instead of hanging it).
fn headless(browser: &Path, profile: &Path, url: &str, extra: &[&str]) -> (String, String, f64) {
    let t = Instant::now();
    let mut child = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--window-size=1280,900",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("chromium starts");
    // Drain both pipes on threads (the DOM dump is larger than a pipe's buffer).
    let mut so = child.stdout.take().unwrap();
    let mut se = child.stderr.take().unwrap();
    let ho = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut so, &mut s).ok();
        s
    });
    let he = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut se, &mut s).ok();
        s
    });
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let (out, err) = (ho.join().unwrap(), he.join().unwrap());
            assert!(status.success(), "chromium failed ({status}):\n{err}");
            return (out, err, t.elapsed().as_secs_f64());
        }
        if t.elapsed() > Duration::from_secs(90) {
            child.kill().ok();
            panic!("chromium did not finish within 90 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The value of `data-NAME` on the dumped <body>.
fn body_data(dom: &str, name: &str) -> Option<String> {
    let start = dom.find("<body")?;
    let tag = &dom[start..start + dom[start..].find('>')?];
    let key = format!("data-{name}=\"");
    let at = tag.find(&key)? + key.len();
    Some(tag[at..at + tag[at..].find('"')?].to_string())
}

#[test]
fn the_run_page_draws_the_model_and_the_timeline_in_a_headless_browser() {
    if !require("ONNX Runtime", ort_available())
        || !require(
            "ffmpeg",
            Command::new("ffmpeg").arg("-version").output().is_ok(),
        )
    {
        return;
    }
    let Some(browser) = chromium() else {
        require("chromium (headless browser)", false);
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let run = tmp.path().join("run");
    run_ok(
        endosfm()
            .args(["-q", "scene", "render"])
            .arg(root().join("scenes/easy_pinhole.toml"))
            .arg("--out")
            .arg(&scene)
            .args(["--frames", "32", "--scale", "0.5", "--no-mesh"]),
    );
    run_ok(
        endosfm()
            .args(["-q", "reconstruct"])
            .arg(scene.join("video.mp4"))
            .arg("--out")
            .arg(&run)
            .args(["--camera", "PINHOLE", "--camera-params", "120,120,120,120"])
            .args(["--overlap", "4", "--step", "2"]),
    );
    let page = run.join("report.html");
    let printed = run_ok(endosfm().arg("view").arg(&run));
    assert_eq!(
        printed.trim(),
        page.display().to_string(),
        "prints the page"
    );
    let html = std::fs::read_to_string(&page).unwrap();
    // Self-contained: nothing fetched at view time.
    for needle in [
        "<script src",
        "<link",
        "src=\"http",
        "href=\"http",
        "url(http",
    ] {
        assert!(!html.contains(needle), "the page references '{needle}'");
    }
    let decoded = std::fs::read_to_string(run.join("frames.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .count();
    assert!(decoded > 0);
    let points: usize = std::fs::read_dir(run.join("sparse"))
        .unwrap()
        .map(|e| {
            endosfm_colmap::Reconstruction::read(e.unwrap().path())
                .unwrap()
                .points3d()
                .len()
        })
        .sum();
    assert!(points > 100, "the reconstruction has {points} points");

    let profile = tmp.path().join("chromium-profile");
    let url = format!("file://{}", page.display());
    // #selftest: the script also picks the first point on screen, as a click there would.
    let (dom, log, seconds) = headless(
        &browser,
        &profile,
        &format!("{url}#selftest"),
        &[
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=5000",
            "--dump-dom",
        ],
    );
    eprintln!(
        "page {} bytes, {points} points, {decoded} frames; chromium --dump-dom {seconds:.2} s, script ready at {} ms",
        html.len(),
        body_data(&dom, "ready-ms").unwrap_or_default()
    );
    let console_errors: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("CONSOLE") || l.contains("Uncaught"))
        .collect();
    assert!(
        console_errors.is_empty(),
        "console messages:\n{}",
        console_errors.join("\n")
    );
    assert_eq!(
        body_data(&dom, "errors"),
        None,
        "script errors recorded in the DOM"
    );
    assert_eq!(
        body_data(&dom, "ready").as_deref(),
        Some("1"),
        "the script finished"
    );
    let entries: usize = body_data(&dom, "timeline-entries")
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(entries, decoded, "one timeline entry per decoded frame");
    let drawn: usize = body_data(&dom, "points-drawn").unwrap().parse().unwrap();
    assert_eq!(drawn, points, "every point embedded (under the budget)");
    let lit: usize = body_data(&dom, "canvas-pixels").unwrap().parse().unwrap();
    assert!(lit > 2000, "the canvas shows {lit} non-background pixels");

    let track: usize = body_data(&dom, "picked-track")
        .expect("a point picked")
        .parse()
        .unwrap();
    assert!(track >= 2, "a picked point has a track of {track}");
    let text = body_data(&dom, "picked-text").unwrap();
    assert!(
        text.contains(&format!("track length {track} observations"))
            && text.contains("reprojection error"),
        "the pick box says '{text}'"
    );

    let shot = tmp.path().join("page.png");
    let arg = format!("--screenshot={}", shot.display());
    headless(
        &browser,
        &profile,
        &url,
        &[&arg, "--virtual-time-budget=5000"],
    );
    let png = std::fs::read(&shot).expect("a screenshot");
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000);
    if let Some(dir) = std::env::var_os("ENDOSFM_VIEW_SCREENSHOT_DIR") {
        std::fs::copy(&shot, Path::new(&dir).join("view_page.png")).unwrap();
    }
}
