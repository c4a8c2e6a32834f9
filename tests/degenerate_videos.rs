//! Videos whose motion cannot be measured (issue #19, "Bad input"): a black video and a
//! featureless gray one end, with both presets, with exit code 1, a decision and a reason for
//! every decoded frame in frames.csv, and a message that says what the frames were; never a hang,
//! a panic or a bare "no model".

use std::path::Path;
use std::process::Command;

mod common;
use common::{endosfm, pipeline_tools, stderr};

/// Three seconds at 10 frames/s of one flat colour, 160x120.
fn encode(out: &Path, color: &str) {
    let status = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!("color=c={color}:s=160x120:d=3:r=10"))
        .args(["-pix_fmt", "yuv420p"])
        .arg(out)
        .status()
        .expect("ffmpeg runs");
    assert!(status.success(), "ffmpeg encoding {}", out.display());
}

#[test]
fn black_and_featureless_videos_end_with_a_reason_per_frame() {
    if !pipeline_tools() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for color in ["black", "gray"] {
        let video = dir.path().join(format!("{color}.mp4"));
        encode(&video, color);
        for preset in ["exhaustive", "fast"] {
            let out = dir.path().join(format!("{color}_{preset}"));
            let run = endosfm()
                .args(["-q", "--threads", "2", "reconstruct"])
                .arg(&video)
                .arg("--out")
                .arg(&out)
                .args(["--preset", preset])
                .output()
                .unwrap();
            let err = stderr(&run);
            assert_eq!(run.status.code(), Some(1), "{color} {preset}: {err}");
            assert!(err.contains("no model: "), "{color} {preset}: {err}");
            assert!(!err.contains("panicked"), "{color} {preset}: {err}");
            let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
            let rows: Vec<Vec<&str>> = csv
                .lines()
                .skip(1)
                .map(|l| l.split(',').collect())
                .collect();
            assert_eq!(rows.len(), 30, "{color} {preset}: {csv}");
            for r in &rows {
                let kept = r[2] == "1";
                assert_eq!(kept, r[3] == "kept", "{color} {preset}: {csv}");
                assert!(!r[3].is_empty(), "{color} {preset}: {csv}");
            }
            let expected = match (color, preset) {
                // No lit pixel: no endoscope mask, and every frame dropped as underexposed.
                ("black", _) => {
                    "frame selection kept 0 of 30 decoded frames (dropped: 30 underexposed)"
                }
                // Flat gray: nothing to match, so no verified pair (and no keyframe).
                ("gray", "exhaustive") => "no verified image pairs",
                _ => "0 keyframes (matching verified no pair of frames)",
            };
            assert!(err.contains(expected), "{color} {preset}: {err}");
            assert!(err.contains("frames.csv"), "{color} {preset}: {err}");
        }
    }
}
