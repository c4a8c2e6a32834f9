//! Reading a video's stream parameters with ffprobe.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

use crate::error::{Result, VideoError};
use crate::tools::FfmpegTools;

/// The first real video stream of a file (attached pictures such as cover art are skipped),
/// with the sizes as stored: rotation metadata is reported but never applied.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// The probed file.
    pub path: PathBuf,
    /// Container format name(s) as ffprobe reports them (e.g. "mov,mp4,m4a,3gp,3g2,mj2").
    pub format_name: String,
    /// Codec name (e.g. "h264").
    pub codec_name: String,
    /// Stored width in pixels.
    pub width: u32,
    /// Stored height in pixels.
    pub height: u32,
    /// Stream time base as (numerator, denominator).
    pub time_base: (i64, i64),
    /// Nominal frame rate (`r_frame_rate`), if known.
    pub frame_rate: Option<f64>,
    /// Average frame rate (`avg_frame_rate`), if known.
    pub avg_frame_rate: Option<f64>,
    /// The rate of [`VideoInfo::fps`] as an exact fraction (numerator, denominator).
    pub fps_ratio: Option<(i64, i64)>,
    /// The container's start time in microseconds, exactly as ffmpeg holds it: ffmpeg shifts
    /// decoded time stamps by it, so seeking must too. None when unknown.
    pub format_start_us: Option<i64>,
    /// Stream start time in seconds (decoded time stamps are reported relative to it).
    pub start_time_s: f64,
    /// Duration in seconds (stream, else container), if known.
    pub duration_s: Option<f64>,
    /// Frame count from the container, if it stores one.
    pub nb_frames: Option<u64>,
    /// Display rotation in degrees from the metadata (informational: frames stay as stored).
    pub rotation_deg: f64,
    /// Whether the file also has an audio stream (it is ignored).
    pub has_audio: bool,
}

impl VideoInfo {
    /// Frames the stream should have: the container's count, else duration x average rate.
    pub fn expected_frames(&self) -> Option<u64> {
        self.nb_frames.or_else(|| {
            let fps = self.avg_frame_rate.or(self.frame_rate)?;
            let d = self.duration_s?;
            Some((d * fps).round() as u64)
        })
    }

    /// The best frame rate known: average, else nominal.
    pub fn fps(&self) -> Option<f64> {
        self.avg_frame_rate.or(self.frame_rate)
    }
}

/// Runs ffprobe on `path`.
pub fn probe(tools: &FfmpegTools, path: &Path) -> Result<VideoInfo> {
    if !path.exists() {
        return Err(VideoError::NotFound {
            path: path.to_path_buf(),
        });
    }
    let out = Command::new(&tools.ffprobe)
        .args([
            "-v",
            "error",
            "-show_streams",
            "-show_format",
            "-of",
            "json",
        ])
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| VideoError::ToolMissing {
            tool: "ffprobe",
            env: "FFPROBE",
            tried: format!("{} ({e})", tools.ffprobe.display()),
        })?;
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    if !out.status.success() {
        return Err(VideoError::NotAVideo {
            path: path.to_path_buf(),
            detail: last_lines(&stderr, 3),
        });
    }
    parse_probe_json(path, &out.stdout)
}

pub(crate) fn last_lines(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join(" | ")
}

fn parse_rational(v: Option<&Value>) -> Option<(i64, i64)> {
    let s = v?.as_str()?;
    let (n, d) = s.split_once('/')?;
    let (n, d): (i64, i64) = (n.trim().parse().ok()?, d.trim().parse().ok()?);
    (n > 0 && d > 0).then_some((n, d))
}

fn parse_f64(v: Option<&Value>) -> Option<f64> {
    match v? {
        Value::String(s) => s.parse().ok(),
        Value::Number(n) => n.as_f64(),
        _ => None,
    }
    .filter(|x: &f64| x.is_finite())
}

/// ffprobe prints microsecond times as `%f` (`1.466667`, `-0.033000`): read them back exactly,
/// without a detour through floating point.
fn parse_micros(s: &str) -> Option<i64> {
    let s = s.trim();
    let (neg, s) = match s.strip_prefix('-') {
        Some(r) => (true, r),
        None => (false, s),
    };
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    if int.is_empty()
        || frac.len() > 6
        || !(int.bytes().chain(frac.bytes())).all(|b| b.is_ascii_digit())
    {
        return None;
    }
    let frac_us: i64 = format!("{frac:0<6}").parse().ok()?;
    let v = int
        .parse::<i64>()
        .ok()?
        .checked_mul(1_000_000)?
        .checked_add(frac_us)?;
    Some(if neg { -v } else { v })
}

fn parse_probe_json(path: &Path, json: &[u8]) -> Result<VideoInfo> {
    let bad = |detail: String| VideoError::ToolOutput {
        path: path.to_path_buf(),
        tool: "ffprobe",
        detail,
    };
    let root: Value =
        serde_json::from_slice(json).map_err(|e| bad(format!("invalid JSON: {e}")))?;
    let streams = root
        .get("streams")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    let format = root.get("format").cloned().unwrap_or(Value::Null);
    let format_name = format
        .get("format_name")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    // The tty demuxer "decodes" any text file as ANSI art: that is never a video.
    if format_name == "tty" {
        return Err(VideoError::NotAVideo {
            path: path.to_path_buf(),
            detail: "text file (ffmpeg's tty demuxer)".into(),
        });
    }
    let has_audio = streams
        .iter()
        .any(|s| s.get("codec_type").and_then(Value::as_str) == Some("audio"));
    let stream = streams.iter().find(|s| {
        s.get("codec_type").and_then(Value::as_str) == Some("video")
            && s.get("disposition")
                .and_then(|d| d.get("attached_pic"))
                .and_then(Value::as_i64)
                .unwrap_or(0)
                == 0
    });
    let Some(stream) = stream else {
        return Err(VideoError::NoVideoStream {
            path: path.to_path_buf(),
        });
    };
    let dim = |k: &str| {
        stream
            .get(k)
            .and_then(Value::as_u64)
            .filter(|&v| v > 0 && v <= u32::MAX as u64)
            .map(|v| v as u32)
    };
    let (Some(width), Some(height)) = (dim("width"), dim("height")) else {
        return Err(VideoError::NotAVideo {
            path: path.to_path_buf(),
            detail: "the video stream has no frame size".into(),
        });
    };
    let rate = |k: &str| parse_rational(stream.get(k)).map(|(n, d)| n as f64 / d as f64);
    let rotation_deg = stream
        .get("side_data_list")
        .and_then(Value::as_array)
        .and_then(|l| l.iter().find_map(|sd| parse_f64(sd.get("rotation"))))
        .or_else(|| parse_f64(stream.get("tags").and_then(|t| t.get("rotate"))))
        .unwrap_or(0.0);
    Ok(VideoInfo {
        path: path.to_path_buf(),
        format_name,
        codec_name: stream
            .get("codec_name")
            .and_then(Value::as_str)
            .unwrap_or("unknown")
            .to_string(),
        width,
        height,
        time_base: parse_rational(stream.get("time_base")).unwrap_or((1, 1_000_000)),
        frame_rate: rate("r_frame_rate"),
        avg_frame_rate: rate("avg_frame_rate"),
        fps_ratio: parse_rational(stream.get("avg_frame_rate"))
            .or_else(|| parse_rational(stream.get("r_frame_rate"))),
        format_start_us: format
            .get("start_time")
            .and_then(Value::as_str)
            .and_then(parse_micros),
        start_time_s: parse_f64(stream.get("start_time"))
            .or_else(|| parse_f64(format.get("start_time")))
            .unwrap_or(0.0),
        duration_s: parse_f64(stream.get("duration")).or_else(|| parse_f64(format.get("duration"))),
        nb_frames: stream
            .get("nb_frames")
            .and_then(|v| v.as_str().and_then(|s| s.parse().ok()).or(v.as_u64()))
            .filter(|&n| n > 0),
        rotation_deg,
        has_audio,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = r#"{
      "streams": [
        {"index": 0, "codec_name": "mjpeg", "codec_type": "video", "width": 300, "height": 300,
         "disposition": {"attached_pic": 1}, "r_frame_rate": "90000/1", "time_base": "1/90000"},
        {"index": 1, "codec_name": "h264", "codec_type": "video", "width": 64, "height": 48,
         "r_frame_rate": "30000/1001", "avg_frame_rate": "30000/1001", "time_base": "1/30000",
         "start_time": "0.033367", "duration": "2.002000", "nb_frames": "60",
         "disposition": {"attached_pic": 0},
         "side_data_list": [{"side_data_type": "Display Matrix", "rotation": -90}]},
        {"index": 2, "codec_type": "audio", "codec_name": "aac"}
      ],
      "format": {"format_name": "mov,mp4,m4a,3gp,3g2,mj2", "duration": "2.1"}
    }"#;

    #[test]
    fn parses_first_real_video_stream() {
        let i = parse_probe_json(Path::new("x.mp4"), SAMPLE.as_bytes()).unwrap();
        assert_eq!((i.width, i.height), (64, 48));
        assert_eq!(i.codec_name, "h264");
        assert_eq!(i.time_base, (1, 30000));
        assert!((i.fps().unwrap() - 29.97002997).abs() < 1e-6);
        assert_eq!(i.nb_frames, Some(60));
        assert_eq!(i.expected_frames(), Some(60));
        assert_eq!(i.rotation_deg, -90.0);
        assert!((i.start_time_s - 0.033367).abs() < 1e-12);
        assert!(i.has_audio);
        assert_eq!(i.fps_ratio, Some((30000, 1001)));
        assert_eq!(i.format_start_us, None);
    }

    #[test]
    fn microsecond_times_parse_exactly() {
        assert_eq!(parse_micros("1.466667"), Some(1_466_667));
        assert_eq!(parse_micros("-0.033000"), Some(-33_000));
        assert_eq!(parse_micros("2"), Some(2_000_000));
        assert_eq!(parse_micros("0.5"), Some(500_000));
        for bad in ["", "N/A", "1.2345678", "1e3", "-", ".5"] {
            assert_eq!(parse_micros(bad), None, "{bad}");
        }
    }

    #[test]
    fn audio_only_and_garbage_are_typed_errors() {
        let audio = r#"{"streams":[{"codec_type":"audio"}],"format":{"format_name":"wav"}}"#;
        assert!(matches!(
            parse_probe_json(Path::new("a.wav"), audio.as_bytes()),
            Err(VideoError::NoVideoStream { .. })
        ));
        assert!(matches!(
            parse_probe_json(Path::new("a"), b"{not json"),
            Err(VideoError::ToolOutput { .. })
        ));
        let tty = r#"{"streams":[{"codec_type":"video","width":640,"height":400}],"format":{"format_name":"tty"}}"#;
        assert!(matches!(
            parse_probe_json(Path::new("a.txt"), tty.as_bytes()),
            Err(VideoError::NotAVideo { .. })
        ));
    }
}
