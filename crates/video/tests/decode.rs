//! Decoding videos and image folders made by the tests themselves (ffmpeg encodes them).

mod common;

use std::path::Path;

use common::*;
use endosfm_video::{DecodeOptions, Frame, FrameSource, SourceKind, VideoError};
use image::GrayImage;

fn decode_all(
    tools: &endosfm_video::FfmpegTools,
    path: &Path,
    opts: &DecodeOptions,
) -> (Vec<Frame>, endosfm_video::DecodeReport) {
    let mut src = FrameSource::open_video(tools, path, opts).unwrap();
    let frames: Vec<Frame> = (&mut src).map(|f| f.unwrap()).collect();
    (frames, src.report())
}

fn drawn_frames(n: usize, w: u32, h: u32) -> Vec<GrayImage> {
    (0..n)
        .map(|i| textured(w, h, 2 * i as i64, i as i64, 1))
        .collect()
}

#[test]
fn frame_counts_time_stamps_and_pixels_are_exact() {
    let Some(t) = tools("frame_counts_time_stamps_and_pixels_are_exact") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let frames = drawn_frames(30, 64, 40);
    let path = d.path().join("clip.mkv");
    encode_gray(&t, &frames, "25", LOSSLESS, &path);

    let (got, report) = decode_all(&t, &path, &DecodeOptions::default());
    assert_eq!(got.len(), 30);
    assert!(!report.truncated && report.finished, "{report:?}");
    assert_eq!((report.decoded, report.delivered), (30, 30));
    for (i, f) in got.iter().enumerate() {
        assert_eq!(f.index, i as u64);
        assert!(
            (f.timestamp_s - i as f64 / 25.0).abs() < 1e-9,
            "{i}: {}",
            f.timestamp_s
        );
        assert_eq!(f.gray, frames[i], "frame {i} differs");
        assert_eq!(f.image_name(), format!("frame_{i:06}.png"));
    }

    // Step 4 keeps indices 0, 4, 8, ... with their own time stamps.
    let (got, _) = decode_all(
        &t,
        &path,
        &DecodeOptions {
            step: 4,
            ..Default::default()
        },
    );
    let idx: Vec<u64> = got.iter().map(|f| f.index).collect();
    assert_eq!(idx, vec![0, 4, 8, 12, 16, 20, 24, 28]);
    for f in &got {
        assert!((f.timestamp_s - f.index as f64 / 25.0).abs() < 1e-9);
        assert_eq!(f.gray, frames[f.index as usize]);
    }

    // Start/end times: [0.4 s, 0.8 s) is frames 10..19; target 10 fps keeps one per 0.1 s bin.
    let opts = DecodeOptions {
        start_s: Some(0.4),
        end_s: Some(0.8),
        ..Default::default()
    };
    let (got, _) = decode_all(&t, &path, &opts);
    assert_eq!(
        got.iter().map(|f| f.index).collect::<Vec<_>>(),
        (10..20).collect::<Vec<_>>()
    );
    for f in &got {
        assert!(
            (f.timestamp_s - f.index as f64 / 25.0).abs() < 1e-9,
            "{}",
            f.timestamp_s
        );
        assert_eq!(f.gray, frames[f.index as usize]);
    }
    let (got, _) = decode_all(
        &t,
        &path,
        &DecodeOptions {
            target_fps: Some(10.0),
            ..Default::default()
        },
    );
    assert_eq!(
        got.iter().map(|f| f.index).collect::<Vec<_>>(),
        vec![0, 3, 5, 8, 10, 13, 15, 18, 20, 23, 25, 28]
    );
}

#[test]
fn ntsc_rate_time_stamps_and_audio_is_ignored() {
    let Some(t) = tools("ntsc_rate_time_stamps_and_audio_is_ignored") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("ntsc.mp4");
    ffmpeg(
        &t,
        &[
            "-f",
            "lavfi",
            "-i",
            "testsrc2=size=96x64:rate=30000/1001",
            "-f",
            "lavfi",
            "-i",
            "sine=frequency=440:sample_rate=8000",
            "-frames:v",
            "45",
            "-t",
            "1.5",
            "-c:v",
            "libx264",
            "-preset",
            "ultrafast",
            "-pix_fmt",
            "yuv420p",
            "-c:a",
            "aac",
            path.to_str().unwrap(),
        ],
    );
    let (got, report) = decode_all(
        &t,
        &path,
        &DecodeOptions {
            rgb: true,
            ..Default::default()
        },
    );
    assert_eq!(got.len(), 45, "{report:?}");
    for (i, f) in got.iter().enumerate() {
        assert_eq!(f.index, i as u64);
        let expected = i as f64 * 1001.0 / 30000.0;
        assert!(
            (f.timestamp_s - expected).abs() < 1e-9,
            "{i}: {} vs {expected}",
            f.timestamp_s
        );
        let rgb = f.rgb.as_ref().unwrap();
        assert_eq!(
            (rgb.width(), rgb.height(), f.width(), f.height()),
            (96, 64, 96, 64)
        );
    }
    let src = FrameSource::open_video(&t, &path, &DecodeOptions::default()).unwrap();
    match src.kind() {
        SourceKind::Video(info) => {
            assert!(info.has_audio);
            assert!((src.fps().unwrap() - 30000.0 / 1001.0).abs() < 1e-9);
            assert_eq!(info.nb_frames, Some(45));
        }
        k => panic!("{k:?}"),
    }
}

#[test]
fn crop_and_resize() {
    let Some(t) = tools("crop_and_resize") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let frames = drawn_frames(5, 80, 60);
    let path = d.path().join("clip.mkv");
    encode_gray(&t, &frames, "25", LOSSLESS, &path);
    let crop = "40:30:8:6".parse().unwrap();
    let (got, _) = decode_all(
        &t,
        &path,
        &DecodeOptions {
            crop: Some(crop),
            ..Default::default()
        },
    );
    for (i, f) in got.iter().enumerate() {
        let expected = image::imageops::crop_imm(&frames[i], 8, 6, 40, 30).to_image();
        assert_eq!(f.gray, expected, "crop is an exact pixel copy");
    }
    // A flat frame stays flat under any resampling: checks size and value range end to end.
    let flat: Vec<GrayImage> = (0..3)
        .map(|i| GrayImage::from_pixel(80, 60, image::Luma([50 + i * 40])))
        .collect();
    let flat_path = d.path().join("flat.mkv");
    encode_gray(&t, &flat, "25", LOSSLESS, &flat_path);
    let opts = DecodeOptions {
        crop: Some(crop),
        max_side: Some(20),
        ..Default::default()
    };
    let mut src = FrameSource::open_video(&t, &flat_path, &opts).unwrap();
    assert_eq!((src.geometry().width, src.geometry().height), (20, 15));
    for (i, f) in (&mut src).enumerate() {
        let f = f.unwrap();
        assert_eq!((f.width(), f.height()), (20, 15));
        assert!(f.gray.pixels().all(|p| p[0] == 50 + i as u8 * 40));
    }
}

#[test]
fn rotated_video_decodes_in_stored_orientation() {
    let Some(t) = tools("rotated_video_decodes_in_stored_orientation") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let frames = drawn_frames(6, 64, 32);
    let plain = d.path().join("plain.mp4");
    let rotated = d.path().join("rotated.mp4");
    encode_gray(&t, &frames, "25", H264, &plain);
    ffmpeg(
        &t,
        &[
            "-i",
            plain.to_str().unwrap(),
            "-c",
            "copy",
            "-metadata:s:v",
            "rotate=90",
            rotated.to_str().unwrap(),
        ],
    );
    let src = FrameSource::open_video(&t, &rotated, &DecodeOptions::default()).unwrap();
    match src.kind() {
        SourceKind::Video(info) => assert_eq!(info.rotation_deg.abs(), 90.0, "metadata present"),
        k => panic!("{k:?}"),
    }
    drop(src);
    let (a, _) = decode_all(&t, &plain, &DecodeOptions::default());
    let (b, _) = decode_all(&t, &rotated, &DecodeOptions::default());
    assert_eq!(b.len(), 6);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((y.width(), y.height()), (64, 32));
        assert_eq!(x.gray, y.gray);
    }
}

#[test]
fn truncated_stream_keeps_frames_so_far() {
    let Some(t) = tools("truncated_stream_keeps_frames_so_far") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    // Noise-like frames do not compress, so half the file holds about half the frames.
    let frames: Vec<GrayImage> = (0..40)
        .map(|i| textured(64, 48, 0, 0, i as u64 + 10))
        .collect();
    let full = d.path().join("full.mkv");
    encode_gray(&t, &frames, "25", H264, &full);
    let bytes = std::fs::read(&full).unwrap();
    let cut = d.path().join("cut.mkv");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (got, report) = decode_all(&t, &cut, &DecodeOptions::default());
    assert!(got.len() > 5 && got.len() < 40, "{} frames", got.len());
    assert!(report.truncated, "{report:?}");
    assert!(
        report.warnings.iter().any(|w| w.contains("broke")),
        "{report:?}"
    );
    for (i, f) in got.iter().enumerate() {
        assert_eq!(f.index, i as u64);
    }

    // An MP4 whose index (moov atom at the end) is cut off is not readable at all.
    let mp4 = d.path().join("full.mp4");
    encode_gray(&t, &frames, "25", H264, &mp4);
    let bytes = std::fs::read(&mp4).unwrap();
    let cut_mp4 = d.path().join("cut.mp4");
    std::fs::write(&cut_mp4, &bytes[..bytes.len() / 2]).unwrap();
    let err = FrameSource::open_video(&t, &cut_mp4, &DecodeOptions::default()).unwrap_err();
    assert!(matches!(err, VideoError::NotAVideo { .. }), "{err}");
    assert!(err.to_string().contains("cut.mp4"), "{err}");

    // Only the header left: the stream is there but no frame decodes.
    let head = d.path().join("head.mkv");
    std::fs::write(&head, &bytes_of(&full)[..600]).unwrap();
    match FrameSource::open_video(&t, &head, &DecodeOptions::default()) {
        Ok(mut src) => {
            let first = src.next().expect("one item");
            assert!(
                matches!(first, Err(VideoError::NoFrames { .. })),
                "{first:?}"
            );
            assert!(src.next().is_none());
        }
        Err(e) => assert!(matches!(e, VideoError::NotAVideo { .. }), "{e}"),
    }
}

fn bytes_of(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

#[test]
fn bad_inputs_are_typed_errors() {
    let Some(t) = tools("bad_inputs_are_typed_errors") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("nope.mp4");
    assert!(matches!(
        FrameSource::open(&missing, &DecodeOptions::default()),
        Err(VideoError::NotFound { .. })
    ));
    let text = d.path().join("notes.mp4");
    std::fs::write(&text, "this is not a video\n").unwrap();
    let e = FrameSource::open_video(&t, &text, &DecodeOptions::default()).unwrap_err();
    assert!(matches!(e, VideoError::NotAVideo { .. }), "{e}");
    let txt = d.path().join("notes.txt");
    std::fs::write(&txt, "this is not a video either\n").unwrap();
    let e = FrameSource::open_video(&t, &txt, &DecodeOptions::default()).unwrap_err();
    assert!(matches!(e, VideoError::NotAVideo { .. }), "{e}");
    let wav = d.path().join("sound.wav");
    ffmpeg(
        &t,
        &[
            "-f",
            "lavfi",
            "-i",
            "sine",
            "-t",
            "0.2",
            wav.to_str().unwrap(),
        ],
    );
    let e = FrameSource::open_video(&t, &wav, &DecodeOptions::default()).unwrap_err();
    assert!(matches!(e, VideoError::NoVideoStream { .. }), "{e}");

    // A start time after the end: no frames, said so.
    let clip = d.path().join("clip.mkv");
    encode_gray(&t, &drawn_frames(5, 32, 32), "25", LOSSLESS, &clip);
    let mut src = FrameSource::open_video(
        &t,
        &clip,
        &DecodeOptions {
            start_s: Some(10.0),
            ..Default::default()
        },
    )
    .unwrap();
    let e = src.next().unwrap().unwrap_err();
    assert!(
        matches!(e, VideoError::NoFrames { .. }) && e.to_string().contains("start time"),
        "{e}"
    );
    // A crop outside the frame is rejected up front.
    let e = FrameSource::open_video(
        &t,
        &clip,
        &DecodeOptions {
            crop: Some("32:32:1:0".parse().unwrap()),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(matches!(e, VideoError::InvalidOption(_)), "{e}");
}

#[test]
fn dropping_a_source_early_stops_ffmpeg() {
    let Some(t) = tools("dropping_a_source_early_stops_ffmpeg") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("long.mp4");
    ffmpeg(
        &t,
        &[
            "-f",
            "lavfi",
            "-i",
            "testsrc2=size=320x240:rate=25",
            "-t",
            "20",
            "-c:v",
            "libx264",
            "-preset",
            "ultrafast",
            path.to_str().unwrap(),
        ],
    );
    let mut src = FrameSource::open_video(
        &t,
        &path,
        &DecodeOptions {
            queue_len: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let first: Vec<u64> = (&mut src).take(3).map(|f| f.unwrap().index).collect();
    assert_eq!(first, vec![0, 1, 2]);
    let started = std::time::Instant::now();
    drop(src);
    assert!(
        started.elapsed().as_secs() < 5,
        "drop must not wait for the whole video"
    );
}

#[test]
fn image_folder_in_natural_order() {
    let d = tempfile::tempdir().unwrap();
    let frames = drawn_frames(12, 40, 30);
    for (i, f) in frames.iter().enumerate() {
        f.save(d.path().join(format!("img{}.png", i + 1))).unwrap();
    }
    let opts = DecodeOptions {
        folder_fps: 10.0,
        step: 2,
        ..Default::default()
    };
    let mut src = FrameSource::open(d.path(), &opts).unwrap();
    assert_eq!(src.fps(), Some(10.0));
    let got: Vec<Frame> = (&mut src).map(|f| f.unwrap()).collect();
    assert_eq!(got.len(), 6);
    for (k, f) in got.iter().enumerate() {
        let i = 2 * k;
        assert_eq!(f.index, i as u64);
        assert!((f.timestamp_s - i as f64 / 10.0).abs() < 1e-12);
        assert_eq!(
            f.file_name.as_deref(),
            Some(format!("img{}.png", i + 1).as_str())
        );
        assert_eq!(f.gray, frames[i]);
    }
    // An image of another size is an error naming the file.
    GrayImage::new(10, 10)
        .save(d.path().join("img13.png"))
        .unwrap();
    let mut src = FrameSource::open(d.path(), &DecodeOptions::default()).unwrap();
    let last = (&mut src).last().unwrap();
    let e = last.unwrap_err();
    assert!(
        matches!(e, VideoError::SizeMismatch { .. }) && e.to_string().contains("img13.png"),
        "{e}"
    );
}

#[test]
fn keyframes_only_sampling() {
    let Some(t) = tools("keyframes_only_sampling") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let mut frames = drawn_frames(100, 64, 48);
    for f in &mut frames {
        apply_scope_circle(f, 32.0, 24.0, 22.0);
    }
    let path = d.path().join("gop10.mp4");
    let codec = [
        "-c:v",
        "libx264",
        "-preset",
        "ultrafast",
        "-g",
        "10",
        "-keyint_min",
        "10",
        "-sc_threshold",
        "0",
        "-pix_fmt",
        "yuv420p",
    ];
    encode_gray(&t, &frames, "25", &codec, &path);
    let opts = DecodeOptions {
        keyframes_only: true,
        ..Default::default()
    };
    let (got, report) = decode_all(&t, &path, &opts);
    assert_eq!(
        got.iter().map(|f| f.index).collect::<Vec<_>>(),
        (0..10).map(|k| 10 * k).collect::<Vec<_>>()
    );
    for f in &got {
        assert!((f.timestamp_s - f.index as f64 / 25.0).abs() < 1e-9);
    }
    assert!(report.warnings.is_empty(), "{report:?}");
    // Mask detection samples the key frames (10 of them), not a full decoding pass.
    let m = endosfm_video::EndoscopeMask::detect_in_source(
        &path,
        &DecodeOptions::default(),
        &endosfm_video::MaskOptions::default(),
        5,
    )
    .unwrap();
    assert_eq!(m.frames_used, 10);
}

#[test]
fn variable_frame_rate_time_stamps_are_the_container_ones() {
    let Some(t) = tools("variable_frame_rate_time_stamps_are_the_container_ones") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("vfr.mkv");
    // Frame n at n * 40 ms, odd frames 10 ms late: irregular intervals of 50 and 30 ms.
    ffmpeg(
        &t,
        &[
            "-f",
            "lavfi",
            "-i",
            "testsrc2=size=48x32:rate=25",
            "-frames:v",
            "20",
            "-vf",
            "settb=1/1000,setpts=(N*0.04+mod(N\\,2)*0.01)/TB",
            "-fps_mode",
            "passthrough",
            "-enc_time_base",
            "1/1000",
            "-c:v",
            "ffv1",
            path.to_str().unwrap(),
        ],
    );
    let (got, report) = decode_all(&t, &path, &DecodeOptions::default());
    assert_eq!(got.len(), 20, "{report:?}");
    for (n, f) in got.iter().enumerate() {
        let expected = n as f64 * 0.04 + (n % 2) as f64 * 0.01;
        assert_eq!(f.index, n as u64);
        assert!(
            (f.timestamp_s - expected).abs() < 1e-9,
            "{n}: {} vs {expected}",
            f.timestamp_s
        );
    }
}
