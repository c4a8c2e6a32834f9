//! ffmpeg missing: opening a video is a clear typed error with install instructions. Its own test
//! binary, because it changes the process environment.

use endosfm_video::{DecodeOptions, FrameSource, VideoError};

#[test]
fn missing_ffmpeg_says_how_to_install_it() {
    let d = tempfile::tempdir().unwrap();
    let video = d.path().join("clip.mp4");
    std::fs::write(&video, b"\x00\x00\x00\x18ftypmp42").unwrap();
    // The only test in this binary, so changing the environment races with nothing.
    std::env::set_var("ENDOSFM_FFMPEG", d.path().join("no-such-ffmpeg"));
    let err = FrameSource::open(&video, &DecodeOptions::default()).unwrap_err();
    std::env::remove_var("ENDOSFM_FFMPEG");
    assert!(
        matches!(err, VideoError::ToolMissing { tool: "ffmpeg", .. }),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("apt-get install ffmpeg") && msg.contains("scripts/setup.sh"),
        "{msg}"
    );
    assert!(msg.contains("no-such-ffmpeg"), "{msg}");
    // Image folders need no ffmpeg at all.
    let frames = d.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    image::GrayImage::new(8, 8)
        .save(frames.join("0001.png"))
        .unwrap();
    std::env::set_var("ENDOSFM_FFMPEG", d.path().join("no-such-ffmpeg"));
    let n = FrameSource::open(&frames, &DecodeOptions::default())
        .unwrap()
        .count();
    std::env::remove_var("ENDOSFM_FFMPEG");
    assert_eq!(n, 1);
}
