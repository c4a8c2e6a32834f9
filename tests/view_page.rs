//! `endosfm view` in a real headless browser (Debian's chromium, installed by `scripts/setup.sh
//! --test`): a rendered scene is reconstructed, its page written and loaded; the page's script
//! must run without errors, draw the model (non-blank canvas pixels read back from the canvas),
//! put one timeline entry per decoded frame of frames.csv, show a thumbnail of the hovered frame
//! and draw the ground truth's trajectory given with --gt. A batch folder's index page has a row
//! per video whose links open the videos' pages.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{endosfm, ort_available, require};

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
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", "32", "--scale", "0.5", "--no-mesh"],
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
    let printed = run_ok(
        endosfm()
            .arg("view")
            .arg(&run)
            .arg("--input")
            .arg(scene.join("video.mp4"))
            .arg("--gt")
            .arg(&scene),
    );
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

    // Thumbnails: one per decoded frame here (fewer than the page's 300), the hovered frame's own
    // shown in the tip, decoded by the browser at no more than 96 pixels.
    let thumbs: usize = body_data(&dom, "thumbnails").unwrap().parse().unwrap();
    assert_eq!(thumbs, decoded, "a thumbnail per decoded frame");
    let hovered = body_data(&dom, "hover-frame").expect("a frame hovered");
    let tip = body_data(&dom, "hover-tip").unwrap();
    assert!(
        tip.starts_with(&format!("frame {hovered} at ")),
        "the tip describes the hovered frame: '{tip}'"
    );
    assert_eq!(
        body_data(&dom, "hover-thumb").as_deref(),
        Some(hovered.as_str()),
        "the hovered frame's thumbnail is shown"
    );
    let size = body_data(&dom, "thumb-loaded").expect("the thumbnail image decodes");
    let (w, h) = size.split_once('x').unwrap();
    let (w, h): (u32, u32) = (w.parse().unwrap(), h.parse().unwrap());
    assert!(
        w.max(h) <= 96 && w.min(h) >= 16,
        "thumbnail of {w}x{h} pixels"
    );
    // The ground truth, aligned onto every segment, drawn as a path; its error figures embedded.
    let segments = std::fs::read_dir(run.join("sparse")).unwrap().count();
    let refs: usize = body_data(&dom, "reference-paths").unwrap().parse().unwrap();
    assert_eq!(refs, segments, "a ground-truth path per segment on screen");
    for id in [
        "fig-stages",
        "fig-ref0-0",
        "fig-ref0-1",
        "fig-ref0-2",
        "fig-ref0-3",
    ] {
        assert!(
            html.contains(&format!("<img id=\"{id}\" alt=\"figure\"")),
            "figure {id} in the page"
        );
    }
    assert!(html.contains("id=\"reference-table\""));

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

/// A batch of two videos (the same rendered clip under two names): `endosfm view DIR` writes
/// DIR/index.html with a row per video, writes the page a video lacks, and every link opens a
/// page whose script runs.
#[test]
fn the_batch_index_page_links_every_video_s_page() {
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
    common::render_scene(
        "scenes/easy_pinhole.toml",
        &scene,
        &["--frames", "24", "--scale", "0.5", "--no-mesh"],
    );
    let mut manifest = String::new();
    for name in ["first", "second"] {
        manifest += &format!(
            "[[video]]\npath = \"{}\"\nname = \"{name}\"\ncamera = \"PINHOLE\"\n\
             camera-params = \"120,120,120,120\"\nset = [\"match.overlap=4\", \"extract.step=2\"]\n\n",
            scene.join("video.mp4").display()
        );
    }
    let manifest_path = tmp.path().join("videos.toml");
    std::fs::write(&manifest_path, manifest).unwrap();
    let dir = tmp.path().join("batch");
    run_ok(
        endosfm()
            .args(["-q", "batch", "run"])
            .arg(&manifest_path)
            .arg("--out")
            .arg(&dir),
    );
    // One video's page is missing: the index writes it.
    std::fs::remove_file(dir.join("second/report.html")).ok();
    let printed = run_ok(endosfm().arg("view").arg(&dir));
    let index = dir.join("index.html");
    assert_eq!(printed.trim(), index.display().to_string());
    assert!(
        dir.join("second/report.html").is_file(),
        "the missing page is written"
    );

    let profile = tmp.path().join("chromium-profile");
    let (dom, _, _) = headless(
        &browser,
        &profile,
        &format!("file://{}", index.display()),
        &["--virtual-time-budget=2000", "--dump-dom"],
    );
    assert_eq!(body_data(&dom, "ready").as_deref(), Some("1"));
    assert_eq!(
        body_data(&dom, "rows").as_deref(),
        Some("2"),
        "a row per video"
    );
    for name in ["first", "second"] {
        let row_at = dom
            .find(&format!("data-name=\"{name}\""))
            .unwrap_or_else(|| panic!("no row for {name}"));
        let row = &dom[row_at..row_at + dom[row_at..].find("</tr>").unwrap()];
        assert!(row.contains("<td>done</td>"), "{name}: {row}");
        let at = row.find("href=\"").expect("a link") + 6;
        let href = &row[at..at + row[at..].find('"').unwrap()];
        assert_eq!(href, format!("{name}/report.html"));
        let target = dir.join(href);
        let (page_dom, _, _) = headless(
            &browser,
            &profile,
            &format!("file://{}", target.display()),
            &["--virtual-time-budget=5000", "--dump-dom"],
        );
        assert_eq!(
            body_data(&page_dom, "ready").as_deref(),
            Some("1"),
            "{name}'s page runs"
        );
        assert_eq!(body_data(&page_dom, "errors"), None);
        let thumbs: usize = body_data(&page_dom, "thumbnails").unwrap().parse().unwrap();
        assert!(
            thumbs > 0,
            "{name}'s page has thumbnails (the manifest's input)"
        );
    }
}
