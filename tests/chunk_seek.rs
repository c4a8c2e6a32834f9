//! Chunks seek to their start frame (`DecodeOptions::seek`) instead of decoding from frame 0:
//! the frames kept (index, time stamp bits, pixels) must be exactly those of decoding from 0, on
//! an MP4 with B-frames and an open GOP, a transport stream with a non-zero start time and a
//! variable-rate Matroska file (which must not seek), for start frames on and off key frames,
//! steps and resizing.

use std::path::Path;
use std::process::Command;

use endosfm_video::{DecodeOptions, FrameSource};

mod common;
use common::{ffmpeg_available, require};

/// Encodes `frames` frames of ffmpeg's testsrc2 (a frame counter on a moving pattern: every
/// frame differs) at 30 fps with libx264, key frames every `gop` frames.
fn encode(out: &Path, frames: u32, gop: u32, extra: &[&str]) {
    let status = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!(
            "testsrc2=size=160x120:rate=30,trim=end_frame={frames}"
        ))
        .args([
            "-c:v", "libx264", "-preset", "veryfast", "-pix_fmt", "yuv420p",
        ])
        .args(["-g", &gop.to_string(), "-sc_threshold", "0"])
        .args(extra)
        .arg(out)
        .status()
        .expect("ffmpeg runs");
    assert!(status.success(), "ffmpeg encoding {}", out.display());
}

/// (index, time stamp bits, gray pixels) of every frame delivered, and the frame sought to.
type Frames = Vec<(u64, u64, Vec<u8>)>;

fn decode(path: &Path, opts: &DecodeOptions) -> (Frames, Option<u64>) {
    let mut src = FrameSource::open(path, opts).unwrap();
    let frames = (&mut src)
        .map(|f| {
            let f = f.unwrap();
            (f.index, f.timestamp_s.to_bits(), f.gray.into_raw())
        })
        .collect();
    let report = src.report();
    assert!(report.finished && !report.truncated, "{report:?}");
    (frames, report.sought_to)
}

/// Seeking and decoding from 0 agree for `start..end` with `step`; returns the frame sought to.
fn same_frames(path: &Path, start: u64, end: u64, step: u32, max_side: Option<u32>) -> Option<u64> {
    let opts = DecodeOptions {
        start_frame: Some(start),
        end_frame: Some(end),
        step,
        max_side,
        ..Default::default()
    };
    let (want, none) = decode(
        path,
        &DecodeOptions {
            seek: false,
            ..opts.clone()
        },
    );
    assert_eq!(none, None);
    let (got, sought) = decode(path, &opts);
    let what = format!("{} frames {start}..{end} step {step}", path.display());
    let first = start.div_ceil(step as u64) * step as u64;
    let indices: Vec<u64> = want.iter().map(|f| f.0).collect();
    let expected: Vec<u64> = (first..end).step_by(step as usize).collect();
    assert_eq!(indices, expected, "{what}: decoding from 0");
    assert_eq!(got.len(), want.len(), "{what}: frame count");
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g.0, w.0, "{what}: index");
        assert_eq!(
            f64::from_bits(g.1),
            f64::from_bits(w.1),
            "{what}: time stamp of frame {}",
            w.0
        );
        assert!(g.2 == w.2, "{what}: pixels of frame {} differ", w.0);
    }
    sought
}

#[test]
fn seeking_chunks_deliver_the_frames_of_decoding_from_zero() {
    if !require("ffmpeg", ffmpeg_available()) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // B-frames (3, pyramid) and an open GOP of 48 frames: key frames at 0, 48, 96, 144.
    let mp4 = tmp.path().join("bframes.mp4");
    encode(
        &mp4,
        180,
        48,
        &["-bf", "3", "-x264-params", "open-gop=1:b-pyramid=normal"],
    );
    // Start frame 0 and 1 decode from 0 (within the margin of a second).
    assert_eq!(same_frames(&mp4, 0, 20, 1, None), None);
    assert_eq!(same_frames(&mp4, 1, 20, 2, None), None);
    // On a key frame, off key frames (the seek lands in the GOP before), with steps and resize.
    assert_eq!(same_frames(&mp4, 96, 130, 1, None), Some(66));
    // Frame 47 is a leading B-frame of key frame 48, which the decoder drops after seeking
    // there: the check sees the chain start at 48 and seeks to 48 instead.
    assert_eq!(same_frames(&mp4, 77, 120, 1, None), Some(48));
    assert_eq!(same_frames(&mp4, 77, 120, 3, Some(80)), Some(48));
    assert_eq!(same_frames(&mp4, 79, 110, 4, None), Some(49));
    // Near the end: the last frames, the seek target just after an open-GOP key frame.
    assert_eq!(same_frames(&mp4, 175, 180, 1, None), Some(145));

    // MPEG-TS starts its time line at 1.4 s; its seeking is coarse (it may land after the
    // target: then the check restarts from 0).
    let ts = tmp.path().join("offset.ts");
    encode(&ts, 150, 30, &["-bf", "2", "-f", "mpegts"]);
    for (start, step) in [(100, 1), (67, 2), (149, 1)] {
        let sought = same_frames(&ts, start, 150, step, None);
        assert!(
            sought.is_some(),
            "offset.ts from frame {start} decoded from 0"
        );
    }
    // Matroska with a container start time of 2.5 s: millisecond time stamps.
    let mkv = tmp.path().join("offset.mkv");
    encode(&mkv, 150, 45, &["-bf", "2", "-output_ts_offset", "2.5"]);
    assert_eq!(same_frames(&mkv, 100, 150, 1, None), Some(70));
    assert_eq!(same_frames(&mkv, 61, 140, 3, None), Some(31));
    // The fps thinner bins the time stamps: the same bins after a seek.
    let thin = DecodeOptions {
        start_frame: Some(77),
        target_fps: Some(12.0),
        ..Default::default()
    };
    let (want, _) = decode(
        &mkv,
        &DecodeOptions {
            seek: false,
            ..thin.clone()
        },
    );
    let (got, sought) = decode(&mkv, &thin);
    assert_eq!(sought, Some(47));
    // Frames 77..150 are 0.4 bins of 1/12 s apart: bins 30..=59.
    assert_eq!(want.len(), 30, "frames 77..150 at 12 of 30 fps");
    assert!(got == want, "offset.mkv from frame 77 at 12 fps differs");

    // Variable rate: frames after 40 are 1.5 frame times apart. Time stamps no longer give
    // indices, so a chunk after the change must decode from 0.
    let vfr = tmp.path().join("vfr.mkv");
    encode(
        &vfr,
        150,
        30,
        &[
            "-vf",
            "setpts='if(lt(N,40),N,40+(N-40)*3/2)/30/TB'",
            "-fps_mode",
            "vfr",
        ],
    );
    assert_eq!(same_frames(&vfr, 100, 150, 1, None), None);
}
